//! Which exit code an error gets ([`crate::exit`]'s classes): the first cause in its chain that says more
//! than "software error". It knows the error types of every command, so it sits above them, beside `cli`.

use compassd_core::calsetup::SetupError;
use compassd_host::link::LinkError;
use compassd_host::transport::TransportError;
use compassd_host::writeback::WriteError;

use crate::exit::{
    UsageError, CANTCREAT, CONFIG, DATAERR, IOERR, NOINPUT, NOPERM, PREVIOUS_IN_FORCE, SOFTWARE,
    UNAVAILABLE, UNKNOWN_IN_FORCE, USAGE,
};

/// The exit code for an error: the first cause in its chain (outermost first) that says more than
/// "software error". The merging engineer adds `OfflineError::GatesFailed` / `LiveError::GatesFailed` → 65
/// in [`classify`].
pub fn code_for(e: &anyhow::Error) -> u8 {
    e.chain().find_map(classify).unwrap_or(SOFTWARE)
}

/// One cause of an error chain.
type Cause = dyn std::error::Error + 'static;

/// The first class that knows `cause`'s type and says more than "software error".
fn classify(cause: &Cause) -> Option<u8> {
    CLASSES.iter().find_map(|class| class(cause))
}

/// One function per error type (or family), each mapping its variants to their codes; a cause is one type, so
/// at most one of them knows it, except that a file error one of them leaves unclassified may still be a
/// file that could not be written ([`file_not_written`]).
const CLASSES: [fn(&Cause) -> Option<u8>; 17] = [
    write_back,
    usage,
    config,
    transport,
    link,
    service_status,
    incompatible,
    live,
    vehicle,
    write_file,
    mount_mismatch,
    swing,
    offline,
    report,
    file_not_written,
    bad_data,
    io,
];

/// What the module holds after a failed write-back.
fn write_back(cause: &Cause) -> Option<u8> {
    Some(match cause.downcast_ref::<WriteError>()? {
        WriteError::PreviousInForce { .. } => PREVIOUS_IN_FORCE,
        WriteError::Unknown { .. } => UNKNOWN_IN_FORCE,
    })
}

/// A wrong command line: the edge's own checks and the references' arguments.
fn usage(cause: &Cause) -> Option<u8> {
    let setup = matches!(
        cause.downcast_ref::<SetupError>(),
        Some(SetupError::Usage(_))
    );
    (cause.is::<UsageError>() || setup).then_some(USAGE)
}

fn config(cause: &Cause) -> Option<u8> {
    (cause.is::<compassd_config::ConfigError>()
        || cause.is::<compassd_config::SettingsError>()
        || cause.is::<crate::cmd::MountConfigError>())
    .then_some(CONFIG)
}

fn transport(cause: &Cause) -> Option<u8> {
    Some(match cause.downcast_ref::<TransportError>()? {
        TransportError::NotFound(_) | TransportError::Busy(_) | TransportError::HidNotFound(_) => {
            UNAVAILABLE
        }
        TransportError::PermissionDenied(_) => NOPERM,
        TransportError::Other { .. } => IOERR,
    })
}

/// A refusal or an unexpected reply is not classified: a software error.
fn link(cause: &Cause) -> Option<u8> {
    match cause.downcast_ref::<LinkError>()? {
        LinkError::Timeout { .. }
        | LinkError::Closed(_)
        | LinkError::ForeignVersion { .. }
        | LinkError::Incompatible { .. } => Some(UNAVAILABLE),
        // The configured (or asked-for) rate is what is wrong: 78, as the README and --help say.
        LinkError::RateNotSupported { .. } => Some(CONFIG),
        _ => None,
    }
}

/// `compassd status` asking the service.
fn service_status(cause: &Cause) -> Option<u8> {
    use crate::cmd::status::ServiceStatusError as E;
    let denied = |e: &std::io::Error| e.kind() == std::io::ErrorKind::PermissionDenied;
    Some(match cause.downcast_ref::<E>()? {
        E::NotRunning { source, .. } if denied(source) => NOPERM,
        E::NotRunning { .. } => UNAVAILABLE,
        E::NotFound {
            source: Some(source),
            ..
        } if denied(source) => NOPERM,
        E::NotFound { .. } => UNAVAILABLE,
        E::Disabled => CONFIG,
        E::Garbled { .. } => DATAERR,
    })
}

fn incompatible(cause: &Cause) -> Option<u8> {
    cause
        .is::<compassd_protocol::Incompatibility>()
        .then_some(UNAVAILABLE)
}

// `#[error(transparent)]` variants forward their inner error's *source*, so the inner error itself is not in
// the chain: `live` and `vehicle` classify it themselves.

/// `--calibrate`.
fn live(cause: &Cause) -> Option<u8> {
    use crate::live::LiveError as L;
    match cause.downcast_ref::<L>()? {
        L::Link(link) => classify(link),
        L::Setup(SetupError::Usage(_)) => Some(USAGE),
        L::Incompatible(_) | L::OtherModule { .. } => Some(UNAVAILABLE),
        L::Calibration(_) | L::GatesFailed(_) | L::Singular | L::Timeout { .. } => Some(DATAERR),
        L::Io { .. } => Some(CANTCREAT),
        _ => None,
    }
}

/// `--calibrate --vehicle`.
fn vehicle(cause: &Cause) -> Option<u8> {
    use crate::live_vehicle::VehicleError as V;
    match cause.downcast_ref::<V>()? {
        V::Link(link) => classify(link),
        V::Timeout { .. } | V::GatesFailed(_) => Some(DATAERR),
        // The stops contradict the declared mount: the declaration (--mount, [installation] mount) is wrong.
        V::Mount(_) | V::MountYaw { .. } => Some(USAGE),
        V::Setup(SetupError::Usage(_)) => Some(USAGE),
        V::Setup(_) => Some(CANTCREAT),
        _ => None,
    }
}

/// `compassd write` refusing the file; `apply` refusing a GNSS recording that misses the raw one.
fn write_file(cause: &Cause) -> Option<u8> {
    (cause.is::<crate::cmd::write::WriteFileError>()
        || cause.is::<crate::cmd::apply::ApplyGnssError>()
        || cause.is::<crate::cmd::apply::ApplyInputError>())
    .then_some(DATAERR)
}

fn mount_mismatch(cause: &Cause) -> Option<u8> {
    cause
        .is::<compassd_model::install_pipeline::MountMismatch>()
        .then_some(USAGE)
}

/// `compassd swing`.
fn swing(cause: &Cause) -> Option<u8> {
    use compassd_core::swing::SwingError as S;
    match cause.downcast_ref::<S>()? {
        S::Setup(SetupError::Usage(_))
        | S::Mount(_)
        | S::MountYaw(_)
        | S::CourseMountYaw { .. } => Some(USAGE),
        // Their own errors (a missing file, a bad row, an OS error) classify further down the chain.
        S::Csv { .. } | S::Open { .. } | S::Setup(_) => None,
        S::Gnss(g) => gnss_code(g),
        S::Install { .. }
        | S::NotADrive { .. }
        | S::GatesFailed { .. }
        | S::HeadingOffset { .. }
        | S::GnssNotOverlapping { .. }
        | S::Attitude(_) => Some(DATAERR),
    }
}

/// `compassd calibrate`, `apply`, `score`.
fn offline(cause: &Cause) -> Option<u8> {
    use compassd_core::offline::OfflineError as O;
    match cause.downcast_ref::<O>()? {
        O::Setup(SetupError::Usage(_)) => Some(USAGE),
        O::Csv { .. }
        | O::Score { .. }
        | O::Calibration(_)
        | O::TooFewPoses { .. }
        | O::Singular
        | O::GatesFailed { .. } => Some(DATAERR),
        // `#[error(transparent)]`: the GNSS error itself is not in the chain.
        O::Gnss(g) => gnss_code(g),
        _ => None,
    }
}

/// A bad GNSS recording (`apply --gnss`, `swing --gnss`) is bad input (65); one that cannot be read classifies
/// by its OS error (the next cause in the chain).
fn gnss_code(g: &compassd_core::gnss_csv::GnssCsvError) -> Option<u8> {
    match g {
        compassd_core::gnss_csv::GnssCsvError::Io { .. } => None,
        _ => Some(DATAERR),
    }
}

/// A file the set-up cannot write is an output that cannot be created (73), whatever the OS error, unless it
/// is a permission (77): the missing directory of `-o no-dir/cal.toml` is not a missing input (66). (The
/// offline commands' own file errors are classified by their OS error, further down the chain.)
fn file_not_written(cause: &Cause) -> Option<u8> {
    let Some(SetupError::File { action, source, .. }) = cause.downcast_ref::<SetupError>() else {
        return None;
    };
    (action.contains("write") || action.contains("create")).then_some(
        if source.kind() == std::io::ErrorKind::PermissionDenied {
            NOPERM
        } else {
            CANTCREAT
        },
    )
}

/// `compassd report`: a report that cannot be written is 73 (77), a calibration file or a recording it cannot
/// use is bad input (65); a file it cannot open classifies by its OS error further down the chain.
fn report(cause: &Cause) -> Option<u8> {
    use compassd_report::ReportError as R;
    match cause.downcast_ref::<R>()? {
        R::Output { source, .. } if source.kind() == std::io::ErrorKind::PermissionDenied => {
            Some(NOPERM)
        }
        R::Output { .. } => Some(CANTCREAT),
        R::Calibration { .. }
        | R::Input { .. }
        | R::EmptyInput { .. }
        | R::Mismatch { .. }
        | R::Turntable { .. } => Some(DATAERR),
        R::Setup(setup) => classify(setup),
        _ => None,
    }
}

/// A recording or a calibration that is not good enough.
fn bad_data(cause: &Cause) -> Option<u8> {
    if let Some(g) = cause.downcast_ref::<compassd_core::gnss_csv::GnssCsvError>() {
        return gnss_code(g);
    }
    // A calibration file that is not one (a CSV, `synth --module-out`'s truth, another schema, an edited file)
    // is bad input; only failing to serialize one is compassd's own fault.
    if let Some(c) = cause.downcast_ref::<compassd_core::calfile::CalFileError>() {
        return (!matches!(c, compassd_core::calfile::CalFileError::Serialize(_)))
            .then_some(DATAERR);
    }
    (cause.is::<compassd_model::calibrate::CalibrationError>()
        || cause.is::<compassd_model::install::InstallError>()
        || cause.is::<compassd_core::csvio::CsvError>()
        || cause.is::<compassd_model::score::ScoreError>()
        || cause.is::<crate::cmd::score::ScoreInputError>()
        || cause.is::<crate::cmd::score::ScoreHeadingError>())
    .then_some(DATAERR)
}

fn io(cause: &Cause) -> Option<u8> {
    Some(match cause.downcast_ref::<std::io::Error>()?.kind() {
        std::io::ErrorKind::NotFound => NOINPUT,
        std::io::ErrorKind::PermissionDenied => NOPERM,
        _ => IOERR,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn write_back_verdicts_and_transport_errors_have_their_codes() {
        let e = anyhow::Error::new(WriteError::Unknown {
            reason: compassd_host::UnknownCause::Write(
                compassd_protocol::UnknownReason::Unsettled { passes: 4 },
            ),
            link: compassd_protocol::LinkFaults::default(),
            status_args: "--port p".into(),
        })
        .context("calibration");
        assert_eq!(code_for(&e), UNKNOWN_IN_FORCE);
        let e = anyhow::Error::new(WriteError::PreviousInForce {
            crc: 1,
            calibration_id: 2,
            why: compassd_protocol::WriteFailure::Unconfirmed,
            link: compassd_protocol::LinkFaults::default(),
        });
        assert_eq!(code_for(&e), PREVIOUS_IN_FORCE);
        let e = anyhow::Error::new(TransportError::Busy("/dev/x".into()));
        assert_eq!(code_for(&e), UNAVAILABLE);
        let e = anyhow::Error::new(TransportError::PermissionDenied("/dev/x".into()));
        assert_eq!(code_for(&e), NOPERM);
        assert_eq!(code_for(&anyhow::anyhow!("something")), SOFTWARE);
        // A bad GNSS recording is bad data (it was 70, a software error); an unreadable one is its OS error.
        let gnss = "t,speed_mps,track_deg,climb_mps\n1,NaN,,\n";
        let Err(bad) = compassd_core::gnss_csv::read_gnss(gnss.as_bytes()) else {
            panic!("a NaN speed was read");
        };
        let e = anyhow::Error::new(compassd_core::offline::OfflineError::from(bad));
        assert_eq!(code_for(&e), DATAERR);
        let path = std::path::Path::new("/nonexistent/gnss.csv");
        let Err(missing) = compassd_core::gnss_csv::read_gnss_file(path) else {
            panic!("a missing file was read");
        };
        let e = anyhow::Error::new(compassd_core::offline::OfflineError::from(missing));
        assert_eq!(code_for(&e), NOINPUT);
        // Through `#[error(transparent)]` variants.
        let e = anyhow::Error::new(crate::live::LiveError::Link(LinkError::Closed(
            compassd_host::link::CloseCause::EndOfStream,
        )));
        assert_eq!(code_for(&e), UNAVAILABLE);
        // An unplug during `--calibrate`: the link's class through the variant that names the recording.
        let e = anyhow::Error::new(crate::live::LiveError::LinkLost {
            source: LinkError::Closed(compassd_host::link::CloseCause::EndOfStream),
            poses: 5,
            raw: "cal/raw.csv".into(),
            waited_s: Some(30.0),
        });
        assert_eq!(code_for(&e), UNAVAILABLE);
        // `score` on another recording's truth was 70.
        let e = anyhow::Error::new(compassd_model::score::ScoreError::NothingMatched)
            .context("out.csv against truth.csv");
        assert_eq!(code_for(&e), DATAERR);
        let refused = compassd_model::calibrate::CalibrationError::TooFewPoses { have: 3, need: 6 };
        let e = anyhow::Error::new(compassd_core::offline::OfflineError::Calibration(
            refused.clone(),
        ));
        assert_eq!(code_for(&e), DATAERR);
        let e = anyhow::Error::new(crate::live::LiveError::Calibration(refused));
        assert_eq!(code_for(&e), DATAERR);
    }

    /// Issue 22, item 4: an unsupported rate is a configuration error (78), however it reaches the edge.
    #[test]
    fn an_unsupported_rate_exits_78_and_every_link_error_has_its_class() {
        let rate = || LinkError::RateNotSupported {
            rate_hz: 33,
            supported: Some(vec![10, 50, 100]),
        };
        assert_eq!(code_for(&anyhow::Error::new(rate())), CONFIG);
        assert_eq!(CONFIG, 78);
        let e = anyhow::Error::new(rate()).context("starting the streams");
        assert_eq!(code_for(&e), CONFIG);
        let e = anyhow::Error::new(crate::live::LiveError::Link(rate()));
        assert_eq!(code_for(&e), CONFIG);
        let e = anyhow::Error::new(crate::live_vehicle::VehicleError::Link(rate()));
        assert_eq!(code_for(&e), CONFIG);
        let unavailable = [
            LinkError::Timeout {
                what: compassd_host::Request::Status,
                timeout_ms: 500,
                attempts: 10,
                heard: compassd_protocol::LinkFaults::default(),
            },
            LinkError::Closed(compassd_host::link::CloseCause::EndOfStream),
            LinkError::ForeignVersion {
                what: compassd_host::Request::DeviceInfo,
                version: compassd_protocol::Version::new(2, 0),
            },
        ];
        for l in unavailable {
            assert_eq!(code_for(&anyhow::Error::new(l.clone())), UNAVAILABLE, "{l}");
        }
        // A refusal or an unexpected reply is not classified: a software error.
        let nak = LinkError::Nak {
            what: compassd_host::Request::Commit,
            code: compassd_protocol::ErrorCode::Busy,
        };
        assert_eq!(code_for(&anyhow::Error::new(nak)), SOFTWARE);
    }

    /// A file the set-up cannot write is 73 (77 for a permission), not its OS error's class; the offline
    /// commands' file errors keep their OS error's (as before the classes became a table).
    #[test]
    fn a_file_the_setup_cannot_write_is_73_and_offline_file_errors_keep_their_os_class() {
        use compassd_core::offline::OfflineError;
        let setup = |kind: std::io::ErrorKind| {
            anyhow::Error::new(SetupError::File {
                path: "no-dir/cal.toml".into(),
                action: "cannot write",
                source: std::io::Error::from(kind),
            })
        };
        assert_eq!(code_for(&setup(std::io::ErrorKind::NotFound)), CANTCREAT);
        assert_eq!(
            code_for(&setup(std::io::ErrorKind::PermissionDenied)),
            NOPERM
        );
        let offline = |action, kind: std::io::ErrorKind| {
            anyhow::Error::new(OfflineError::File {
                path: "f.csv".into(),
                action,
                source: std::io::Error::from(kind),
            })
        };
        assert_eq!(
            code_for(&offline("cannot open", std::io::ErrorKind::NotFound)),
            NOINPUT
        );
        assert_eq!(
            code_for(&offline("cannot write", std::io::ErrorKind::StorageFull)),
            IOERR
        );
    }

    /// A file given as `--calibration` that is not a calibration (a raw CSV, `synth --module-out`'s module)
    /// exited 70, a software error; it is bad input (65). A report that cannot be written exited 66; it is 73,
    /// and a recording the report cannot use is 65.
    #[test]
    #[allow(clippy::unwrap_used)]
    fn a_file_that_is_no_calibration_is_bad_input_and_a_report_not_written_is_73() {
        let dir = tempfile::tempdir().unwrap();
        let csv = dir.path().join("raw.csv");
        std::fs::write(&csv, "t,ax,ay,az,mx,my,mz\n0,0,0,-16000,100,0,200\n").unwrap();
        let module = dir.path().join("module.toml");
        std::fs::write(
            &module,
            "hard_iron_ut = [1.0, 2.0, 3.0]\naccel_noise_counts = 40.0\n",
        )
        .unwrap();
        for p in [&csv, &module] {
            let e = anyhow::Error::new(compassd_core::calsetup::load_calibration(p).unwrap_err());
            assert_eq!(code_for(&e), DATAERR, "{e:#}");
        }
        let output = compassd_report::ReportError::Output {
            path: "no-dir/report.html".into(),
            source: std::io::Error::from(std::io::ErrorKind::NotFound),
        };
        assert_eq!(code_for(&anyhow::Error::new(output)), CANTCREAT);
        let denied = compassd_report::ReportError::Output {
            path: "/report.html".into(),
            source: std::io::Error::from(std::io::ErrorKind::PermissionDenied),
        };
        assert_eq!(code_for(&anyhow::Error::new(denied)), NOPERM);
        let empty = compassd_report::ReportError::EmptyInput {
            path: "raw.csv".into(),
        };
        assert_eq!(code_for(&anyhow::Error::new(empty)), DATAERR);
    }
}
