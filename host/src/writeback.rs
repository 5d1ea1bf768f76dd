//! Writing a parameter image (a calibration, see the application's `CalibrationFile::device_image`) into the
//! module, and saying exactly what it holds afterwards.
//!
//! The procedure is [`compassd_protocol::Client::write_back`] (`docs/protocol.md` 5.5): read the committed
//! bank (the baseline), discard, stage every parameter, read each staged value back, commit with the image's
//! CRC-32C, read the committed bank back. After any unanswered, refused or ambiguous step it discards until
//! acknowledged and reads the committed bank again before concluding, so the result is one of:
//!
//! * `Ok(`[`Verified`]`)`: the new calibration is in force (read back);
//! * [`WriteError::PreviousInForce`]: the previous calibration is in force (read back), with why the write
//!   failed;
//! * [`WriteError::Unknown`]: the module stopped answering (or holds neither image): nothing is claimed.

use compassd_protocol::{
    ErrorCode, LinkFaults, ReadingDoubt, RequestError, Step, UnknownReason, WriteFailure,
    WriteOutcome, PARAM_COUNT,
};
use thiserror::Error;

use crate::link::DeviceLink;

/// A write whose result was read back: the new image is in force.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Verified {
    /// Parameters written and verified.
    pub parameters: usize,
    /// CRC-32C of the image now committed (read back).
    pub stored_crc: u32,
    /// Its `calibration_id`.
    pub calibration_id: u32,
    /// What the link delivered during the write (replies naming no request of the session are a link fault to
    /// report even though every claim above was read back; [`Verified::link_warning`]).
    pub link: LinkFaults,
}

impl Verified {
    /// A warning about the link, when replies arrived that named no request of this session or answered
    /// nothing: the write verified regardless, but the link is not sound.
    pub fn link_warning(&self) -> Option<String> {
        link_fault_text(&self.link)
    }
}

/// Replies that named no request in flight, as a link fault with what to do; `None` when there were none.
fn link_fault_text(link: &LinkFaults) -> Option<String> {
    let mut parts = Vec::new();
    if link.other_session > 0 {
        parts.push(format!(
            "{} replies named requests of an earlier session (a buffering link replays old frames)",
            link.other_session
        ));
    }
    if link.other_request > 0 {
        parts.push(format!(
            "{} replies named other requests of this session (late or duplicated)",
            link.other_request
        ));
    }
    if link.unmatched > 0 {
        parts.push(format!(
            "{} replies answered no request in flight (late copies)",
            link.unmatched
        ));
    }
    (!parts.is_empty()).then(|| {
        format!(
            "link fault: {}; connect the module directly, without adapters or relays that buffer frames",
            parts.join(", ")
        )
    })
}

/// A write that did not put the new image in force. The `Display` text says what the module holds, why the
/// write failed and what the link delivered besides the answers (a link fault, when there was one).
#[derive(Debug, Clone, PartialEq, Error)]
pub enum WriteError {
    /// The committed bank, read after the failure, is the image that was there before.
    #[error("the write failed: {}{}; the previous calibration is in force (verified: committed CRC-32C {crc:08x}, calibration id {calibration_id:08x})", failure_text(*why), link_suffix(link))]
    PreviousInForce {
        /// CRC-32C of the committed image.
        crc: u32,
        /// Its `calibration_id`.
        calibration_id: u32,
        /// What went wrong.
        why: WriteFailure,
        /// What the link delivered during the write.
        link: LinkFaults,
    },
    /// What the module holds is not known.
    #[error(
        "unknown what the module holds: {}{}; run `compassd status {status_args}` when it is back",
        unknown_cause_text(reason),
        link_suffix(link)
    )]
    Unknown {
        /// Why it is not known.
        reason: UnknownCause,
        /// What the link delivered during the write.
        link: LinkFaults,
        /// The arguments that make `compassd status` ask the module, for the advice (`--port PORT` until
        /// [`WriteError::on_port`] or [`WriteError::on_module`] names it).
        status_args: String,
    },
}

/// Why [`WriteError::Unknown`].
#[derive(Debug, Clone, PartialEq)]
pub enum UnknownCause {
    /// The write-back's own verdict.
    Write(UnknownReason),
    /// The link closed before the write-back ended.
    LinkClosed(crate::link::LinkError),
}

fn unknown_cause_text(c: &UnknownCause) -> String {
    match c {
        UnknownCause::Write(r) => unknown_text(*r),
        UnknownCause::LinkClosed(e) => e.to_string(),
    }
}

fn link_suffix(link: &LinkFaults) -> String {
    link_fault_text(link).map_or(String::new(), |t| format!("; {t}"))
}

impl WriteError {
    /// Names the module's serial port in the advice of [`WriteError::Unknown`].
    pub fn on_port(self, port: &str) -> Self {
        self.with_status_args(format!("--port {port}"))
    }

    /// Names the module (a serial port or a USB HID device) in the advice of [`WriteError::Unknown`].
    pub fn on_module(self, spec: &crate::transport::TransportSpec) -> Self {
        self.with_status_args(spec.status_args())
    }

    fn with_status_args(self, status_args: String) -> Self {
        match self {
            Self::Unknown { reason, link, .. } => Self::Unknown {
                reason,
                link,
                status_args,
            },
            other => other,
        }
    }

    fn closed(e: crate::link::LinkError) -> Self {
        Self::Unknown {
            reason: UnknownCause::LinkClosed(e),
            link: LinkFaults::default(),
            status_args: "--port PORT".into(),
        }
    }
}

fn request_text(what: &str, e: RequestError) -> String {
    match e {
        RequestError::Nak { code } => format!("the module refused {what} ({})", code_text(code)),
        RequestError::NoReply { attempts, heard } => {
            crate::link::no_reply_text(&what, &format!("{attempts} attempts"), &heard)
        }
        RequestError::ForeignVersion { version } => {
            format!("the module answered {what} in protocol {version}")
        }
    }
}

fn code_text(code: ErrorCode) -> String {
    format!("{code:?}, code {}", code.to_u8())
}

fn failure_text(f: WriteFailure) -> String {
    match f {
        WriteFailure::Staging { id, error } => {
            request_text(&format!("staging parameter {id}"), error)
        }
        WriteFailure::ReadBackMismatch { id, want, got } => {
            format!("staged parameter {id} read back as {got:#010x}, written {want:#010x}")
        }
        WriteFailure::Commit { error } => request_text("PARAM_COMMIT", error),
        WriteFailure::CommitStatus { status } => {
            format!(
                "the module could not store the image ({})",
                code_text(status)
            )
        }
        WriteFailure::Discard { error } => request_text("PARAM_DISCARD", error),
        WriteFailure::CommitOtherCrc { stored_crc } => format!(
            "COMMIT_DONE reported success but CRC-32C {stored_crc:08x}, not the new image's"
        ),
        WriteFailure::NotKept { reported_crc } => format!(
            "COMMIT_DONE reported the new image in force (CRC-32C {reported_crc:08x}), but two readings of the \
             committed parameters found the previous one: the module did not keep the write (its storage?); \
             write again, and if it recurs, have the module checked"
        ),
        WriteFailure::Unconfirmed => "no COMMIT_DONE confirmed the new image".to_owned(),
    }
}

fn unknown_text(r: UnknownReason) -> String {
    match r {
        UnknownReason::NoAnswer { step, error } => {
            let step = match step {
                Step::Baseline { id } => {
                    format!("reading the committed parameter {id} before the write")
                }
                Step::Discard => "PARAM_DISCARD after a doubt".to_owned(),
                Step::ReadCommitted { id } => {
                    format!("reading the committed parameter {id} after the write")
                }
            };
            request_text(&step, error)
        }
        UnknownReason::Neither {
            crc,
            calibration_id,
        } => format!(
            "the module holds an image that is neither the new one nor the previous one (read twice: CRC-32C {crc:08x}, calibration id {calibration_id:08x})"
        ),
        UnknownReason::Unsettled { passes } => format!(
            "{passes} readings of the committed parameters before the write were contradicted by late answers: the link passes old answers for new ones (a buffering radio or USB-serial bridge?); nothing was written; connect the module directly"
        ),
        UnknownReason::Contradicted {
            commit_reported,
            readings,
        } => {
            let list: Vec<String> = readings
                .iter()
                .map(|r| {
                    let doubt = match r.doubt {
                        None => "",
                        Some(ReadingDoubt::LateAnswer) => ", contradicted by a late answer",
                        Some(ReadingDoubt::Unsettled) => ", not confirmed complete",
                    };
                    format!(
                        "CRC-32C {:08x} calibration id {:08x}{doubt}",
                        r.crc, r.calibration_id
                    )
                })
                .collect();
            let commit = commit_reported.map_or(String::new(), |c| {
                format!("COMMIT_DONE reported the new image (CRC-32C {c:08x}), but ")
            });
            format!(
                "the module answered, but its answers disagree: {commit}{} readings of the committed parameters \
                 read {}; a link that passes old answers for new ones (a buffering radio, a USB-serial bridge, a \
                 relay) sits in between; connect the module directly and read it",
                readings.len(),
                list.join("; ")
            )
        }
    }
}

/// The verdict of a write-back as a result.
pub fn verdict(outcome: WriteOutcome) -> Result<Verified, WriteError> {
    verdict_of(outcome, PARAM_COUNT, LinkFaults::default())
}

/// [`verdict`] of a write-back of `parameters` slots (39 for a schema-2 image), with what the link delivered
/// during it.
fn verdict_of(
    outcome: WriteOutcome,
    parameters: usize,
    link: LinkFaults,
) -> Result<Verified, WriteError> {
    match outcome {
        WriteOutcome::NewInForce {
            crc,
            calibration_id,
        } => Ok(Verified {
            parameters,
            stored_crc: crc,
            calibration_id,
            link,
        }),
        WriteOutcome::PreviousInForce {
            crc,
            calibration_id,
            why,
        } => Err(WriteError::PreviousInForce {
            crc,
            calibration_id,
            why,
            link,
        }),
        WriteOutcome::Unknown { reason } => Err(WriteError::Unknown {
            reason: UnknownCause::Write(reason),
            link,
            status_args: "--port PORT".into(),
        }),
    }
}

/// Writes `image` into the module with the procedure above.
pub async fn write_image(
    link: &mut DeviceLink,
    image: &compassd_protocol::ParamImage,
) -> Result<Verified, WriteError> {
    match link.write_back(*image).await {
        Ok(outcome) => verdict_of(
            outcome,
            PARAM_COUNT,
            link.last_write_back_link().unwrap_or_default(),
        ),
        Err(e) => Err(WriteError::closed(e)),
    }
}

/// Writes a schema-v2 image (`docs/protocol.md` 5.6) with the same procedure: all 39 slots to a schema-2
/// module; to a schema-1 module only the first 26 (the calibration at its reference temperature; the host then
/// corrects the temperature itself).
pub async fn write_image_v2(
    link: &mut DeviceLink,
    image: &compassd_protocol::ParamImageV2,
) -> Result<Verified, WriteError> {
    let parameters = if link.module_schema() == Some(compassd_protocol::PARAM_SCHEMA_VERSION_V2) {
        compassd_protocol::PARAM_COUNT_V2
    } else {
        PARAM_COUNT
    };
    match link.write_back_v2(*image).await {
        Ok(outcome) => verdict_of(
            outcome,
            parameters,
            link.last_write_back_link().unwrap_or_default(),
        ),
        Err(e) => Err(WriteError::closed(e)),
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use compassd_protocol::PARAM_COUNT_V2;

    fn previous(why: WriteFailure) -> WriteOutcome {
        WriteOutcome::PreviousInForce {
            crc: 0x1234_5678,
            calibration_id: 0xC0DE_0001,
            why,
        }
    }

    /// The advice after an unknown outcome names the module as `compassd status` takes it: `--hid VID:PID` for
    /// a USB HID module (it said `--port HID 1209:C0DE`), `--port PATH` for a serial one.
    #[test]
    fn the_unknown_outcomes_advice_names_the_module_as_status_takes_it() {
        let unknown = || WriteError::Unknown {
            reason: UnknownCause::Write(UnknownReason::Unsettled { passes: 4 }),
            link: LinkFaults::default(),
            status_args: "--port PORT".into(),
        };
        let hid: compassd_config::HidId = "1209:C0DE"
            .parse()
            .unwrap_or_else(|e| panic!("a HID id: {e}"));
        let text = unknown()
            .on_module(&crate::transport::TransportSpec::Hid(hid))
            .to_string();
        assert!(
            text.contains("run `compassd status --hid 1209:C0DE`"),
            "{text}"
        );
        let serial = crate::transport::TransportSpec::Serial {
            path: "/dev/compass0".into(),
            baud: 115_200,
        };
        let text = unknown().on_module(&serial).to_string();
        assert!(
            text.contains("run `compassd status --port /dev/compass0`"),
            "{text}"
        );
        assert!(unknown()
            .on_port("/dev/x")
            .to_string()
            .contains("status --port /dev/x`"));
    }

    /// A v2 write refused part-way (a temperature slot out of range, a CRC the module does not hold, a failed
    /// flash write) is reported with the refused step and code, and as the previous calibration in force with
    /// the CRC read back; a verified v2 write counts its 39 parameters.
    #[test]
    fn a_refused_v2_write_says_what_was_refused_and_what_is_in_force() {
        let nak = |code| RequestError::Nak { code };
        let cases = [
            (
                WriteFailure::Staging {
                    id: 33,
                    error: nak(ErrorCode::OutOfRange),
                },
                "the module refused staging parameter 33 (OutOfRange, code 4)",
            ),
            (
                WriteFailure::Commit {
                    error: nak(ErrorCode::CrcMismatch),
                },
                "the module refused PARAM_COMMIT (CrcMismatch, code 7)",
            ),
            (
                WriteFailure::CommitStatus {
                    status: ErrorCode::StorageFailure,
                },
                "the module could not store the image (StorageFailure, code 9)",
            ),
        ];
        for (why, said) in cases {
            let verdict = verdict_of(previous(why), PARAM_COUNT_V2, LinkFaults::default());
            let Err(e @ WriteError::PreviousInForce { .. }) = verdict else {
                panic!("{why:?}: {verdict:?}");
            };
            assert_eq!(
                e.to_string(),
                format!(
                    "the write failed: {said}; the previous calibration is in force (verified: \
                     committed CRC-32C 12345678, calibration id c0de0001)"
                )
            );
        }
        assert_eq!(
            verdict_of(
                WriteOutcome::NewInForce {
                    crc: 0x8EFD_CFB5,
                    calibration_id: 7
                },
                PARAM_COUNT_V2,
                LinkFaults::default()
            ),
            Ok(Verified {
                parameters: 39,
                stored_crc: 0x8EFD_CFB5,
                calibration_id: 7,
                link: LinkFaults::default()
            })
        );
    }

    /// Issue 31, item 3: the three messages that blamed the wrong cause. A read-back lost while the module kept
    /// sending is not "the module stopped answering"; a write COMMIT_DONE OK confirmed is not "left the commit
    /// unconfirmed"; answers that disagree are listed, with what to do; a link fault is named even when the
    /// write verified.
    #[test]
    #[allow(clippy::unwrap_used)]
    fn the_messages_name_the_cause_the_host_saw() {
        let sending = LinkFaults {
            frames: 40,
            unanswered: 20,
            ..LinkFaults::default()
        };
        let lost = WriteOutcome::Unknown {
            reason: UnknownReason::NoAnswer {
                step: Step::ReadCommitted { id: 3 },
                error: RequestError::NoReply {
                    attempts: 20,
                    heard: sending,
                },
            },
        };
        let text = verdict(lost).unwrap_err().to_string();
        assert!(!text.contains("stopped answering"), "{text}");
        assert!(
            text.contains("although it is sending (40 frames arrived)"),
            "{text}"
        );
        assert!(text.contains("the link loses the replies"), "{text}");
        let silent = WriteOutcome::Unknown {
            reason: UnknownReason::NoAnswer {
                step: Step::Discard,
                error: RequestError::NoReply {
                    attempts: 20,
                    heard: LinkFaults {
                        unanswered: 20,
                        ..LinkFaults::default()
                    },
                },
            },
        };
        let text = verdict(silent).unwrap_err().to_string();
        assert!(text.contains("nothing arrived from it"), "{text}");

        let kept_not = previous(WriteFailure::NotKept {
            reported_crc: 0xABCD_0001,
        });
        let text = verdict(kept_not).unwrap_err().to_string();
        assert!(!text.contains("unconfirmed"), "{text}");
        assert!(
            text.contains("COMMIT_DONE reported the new image in force (CRC-32C abcd0001)"),
            "{text}"
        );

        let reading = |crc, doubt| compassd_protocol::Reading {
            crc,
            calibration_id: 0x5EED,
            doubt,
        };
        let readings = [
            reading(0x1111_2222, None),
            reading(0x3333_4444, Some(ReadingDoubt::LateAnswer)),
        ]
        .into_iter()
        .collect();
        let disputed = WriteOutcome::Unknown {
            reason: UnknownReason::Contradicted {
                commit_reported: Some(0xABCD_0001),
                readings,
            },
        };
        let text = verdict(disputed).unwrap_err().to_string();
        assert!(
            text.contains("the module answered, but its answers disagree"),
            "{text}"
        );
        assert!(
            text.contains("COMMIT_DONE reported the new image (CRC-32C abcd0001)"),
            "{text}"
        );
        assert!(text.contains("connect the module directly"), "{text}");
        assert!(text.contains("2 readings of the committed parameters read CRC-32C 11112222 calibration id 00005eed; CRC-32C 33334444 calibration id 00005eed, contradicted by a late answer"), "{text}");

        let replayed = LinkFaults {
            other_session: 12,
            ..LinkFaults::default()
        };
        let ok = verdict_of(
            WriteOutcome::NewInForce {
                crc: 1,
                calibration_id: 2,
            },
            PARAM_COUNT,
            replayed,
        )
        .unwrap();
        let warning = ok.link_warning().unwrap_or_default();
        assert!(
            warning.contains("12 replies named requests of an earlier session"),
            "{warning}"
        );
        assert_eq!(
            verdict(WriteOutcome::NewInForce {
                crc: 1,
                calibration_id: 2
            })
            .map(|v| v.link_warning()),
            Ok(None)
        );
    }
}
