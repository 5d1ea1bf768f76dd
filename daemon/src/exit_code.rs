//! Which exit code an error gets ([`crate::exit`]'s classes): the first cause in its chain that says more
//! than "software error". It knows the error types of every command, so it sits above them, beside `cli`.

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

/// A bad GNSS recording (`apply --gnss`, `swing --gnss`) is bad input (65); one that cannot be read classifies
/// by its OS error (the next cause in the chain).
fn gnss_code(g: &compassd_core::gnss_csv::GnssCsvError) -> Option<u8> {
    match g {
        compassd_core::gnss_csv::GnssCsvError::Io { .. } => None,
        _ => Some(DATAERR),
    }
}

fn classify(cause: &(dyn std::error::Error + 'static)) -> Option<u8> {
    if let Some(w) = cause.downcast_ref::<WriteError>() {
        return Some(match w {
            WriteError::PreviousInForce { .. } => PREVIOUS_IN_FORCE,
            WriteError::Unknown { .. } => UNKNOWN_IN_FORCE,
        });
    }
    if cause.is::<UsageError>()
        || matches!(
            cause.downcast_ref::<compassd_core::calsetup::SetupError>(),
            Some(compassd_core::calsetup::SetupError::Usage(_))
        )
    {
        return Some(USAGE);
    }
    if cause.is::<compassd_config::ConfigError>() || cause.is::<compassd_config::SettingsError>() {
        return Some(CONFIG);
    }
    if let Some(t) = cause.downcast_ref::<TransportError>() {
        return Some(match t {
            TransportError::NotFound(_)
            | TransportError::Busy(_)
            | TransportError::HidNotFound(_) => UNAVAILABLE,
            TransportError::PermissionDenied(_) => NOPERM,
            TransportError::Other { .. } => IOERR,
        });
    }
    if let Some(l) = cause.downcast_ref::<LinkError>() {
        return match l {
            LinkError::Timeout { .. }
            | LinkError::Closed(_)
            | LinkError::ForeignVersion { .. }
            | LinkError::Incompatible { .. } => Some(UNAVAILABLE),
            // The configured (or asked-for) rate is what is wrong: 78, as the README and --help say.
            LinkError::RateNotSupported { .. } => Some(CONFIG),
            _ => None,
        };
    }
    if let Some(e) = cause.downcast_ref::<crate::cmd::status::ServiceStatusError>() {
        use crate::cmd::status::ServiceStatusError as E;
        return Some(match e {
            E::NotRunning { source, .. }
                if source.kind() == std::io::ErrorKind::PermissionDenied =>
            {
                NOPERM
            }
            E::NotRunning { .. } => UNAVAILABLE,
            E::NotFound {
                source: Some(source),
                ..
            } if source.kind() == std::io::ErrorKind::PermissionDenied => NOPERM,
            E::NotFound { .. } => UNAVAILABLE,
            E::Disabled => CONFIG,
            E::Garbled { .. } => DATAERR,
        });
    }
    if cause.is::<compassd_protocol::Incompatibility>() {
        return Some(UNAVAILABLE);
    }
    // `#[error(transparent)]` variants forward their inner error's *source*, so the inner error itself is not
    // in the chain: classify it here.
    if let Some(l) = cause.downcast_ref::<crate::live::LiveError>() {
        return match l {
            crate::live::LiveError::Link(link) => classify(link),
            crate::live::LiveError::Calibration(_) => Some(DATAERR),
            crate::live::LiveError::Setup(compassd_core::calsetup::SetupError::Usage(_)) => {
                Some(USAGE)
            }
            crate::live::LiveError::Incompatible(_) => Some(UNAVAILABLE),
            crate::live::LiveError::GatesFailed(_)
            | crate::live::LiveError::Singular
            | crate::live::LiveError::Timeout { .. } => Some(DATAERR),
            crate::live::LiveError::Io { .. } => Some(CANTCREAT),
            _ => None,
        };
    }
    if let Some(v) = cause.downcast_ref::<crate::live_vehicle::VehicleError>() {
        use crate::live_vehicle::VehicleError as V;
        return match v {
            V::Link(link) => classify(link),
            V::Timeout { .. } | V::GatesFailed(_) => Some(DATAERR),
            // The stops contradict the declared mount: the declaration (--mount, [installation] mount) is wrong.
            V::Mount(_) => Some(USAGE),
            V::Setup(compassd_core::calsetup::SetupError::Usage(_)) => Some(USAGE),
            V::Setup(_) => Some(CANTCREAT),
            _ => None,
        };
    }
    if cause.is::<crate::cmd::write::WriteFileError>() {
        return Some(DATAERR);
    }
    if cause.is::<compassd_model::install_pipeline::MountMismatch>() {
        return Some(USAGE);
    }
    if let Some(s) = cause.downcast_ref::<compassd_core::swing::SwingError>() {
        use compassd_core::swing::SwingError as S;
        return match s {
            // Their own errors (a missing file, a bad row, an OS error) classify below.
            S::Csv { .. } | S::Open { .. } => None,
            S::Gnss(g) => gnss_code(g),
            S::Setup(compassd_core::calsetup::SetupError::Usage(_)) | S::Mount(_) => Some(USAGE),
            S::Setup(_) => None,
            S::Install { .. }
            | S::GatesFailed { .. }
            | S::HeadingOffset { .. }
            | S::GnssNotOverlapping { .. }
            | S::Attitude(_) => Some(DATAERR),
        };
    }
    if let Some(o) = cause.downcast_ref::<compassd_core::offline::OfflineError>() {
        return match o {
            compassd_core::offline::OfflineError::Csv { .. }
            | compassd_core::offline::OfflineError::Score { .. } => Some(DATAERR),
            compassd_core::offline::OfflineError::Setup(
                compassd_core::calsetup::SetupError::Usage(_),
            ) => Some(USAGE),
            compassd_core::offline::OfflineError::Calibration(_)
            | compassd_core::offline::OfflineError::TooFewPoses { .. }
            | compassd_core::offline::OfflineError::Singular
            | compassd_core::offline::OfflineError::GatesFailed { .. } => Some(DATAERR),
            // `#[error(transparent)]`: the GNSS error itself is not in the chain.
            compassd_core::offline::OfflineError::Gnss(g) => gnss_code(g),
            _ => None,
        };
    }
    // A file that cannot be written is an output that cannot be created (73), whatever the OS error, unless it
    // is a permission (77): the missing directory of `-o no-dir/cal.toml` is not a missing input (66).
    let written = match (
        cause.downcast_ref::<compassd_core::calsetup::SetupError>(),
        cause.downcast_ref::<compassd_core::offline::OfflineError>(),
    ) {
        (Some(compassd_core::calsetup::SetupError::File { action, source, .. }), _)
        | (_, Some(compassd_core::offline::OfflineError::File { action, source, .. })) => {
            action.contains("write").then_some(source)
        }
        _ => None,
    };
    if let Some(source) = written {
        return Some(if source.kind() == std::io::ErrorKind::PermissionDenied {
            NOPERM
        } else {
            CANTCREAT
        });
    }
    if let Some(g) = cause.downcast_ref::<compassd_core::gnss_csv::GnssCsvError>() {
        return gnss_code(g);
    }
    if cause.is::<compassd_model::calibrate::CalibrationError>()
        || cause.is::<compassd_model::install::InstallError>()
        || cause.is::<compassd_core::csvio::CsvError>()
    {
        return Some(DATAERR);
    }
    if let Some(io) = cause.downcast_ref::<std::io::Error>() {
        return Some(match io.kind() {
            std::io::ErrorKind::NotFound => NOINPUT,
            std::io::ErrorKind::PermissionDenied => NOPERM,
            _ => IOERR,
        });
    }
    None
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
            port: "p".into(),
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
                what: "x".into(),
                timeout_ms: 500,
                attempts: 10,
                heard: compassd_protocol::LinkFaults::default(),
            },
            LinkError::Closed(compassd_host::link::CloseCause::EndOfStream),
            LinkError::ForeignVersion {
                what: "x".into(),
                version: compassd_protocol::Version::new(2, 0),
            },
        ];
        for l in unavailable {
            assert_eq!(code_for(&anyhow::Error::new(l.clone())), UNAVAILABLE, "{l}");
        }
        // A refusal or an unexpected reply is not classified: a software error.
        let nak = LinkError::Nak {
            what: "x".into(),
            code: compassd_protocol::ErrorCode::Busy,
        };
        assert_eq!(code_for(&anyhow::Error::new(nak)), SOFTWARE);
    }
}
