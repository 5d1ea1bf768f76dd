//! Writing a parameter image (a calibration, see the application's `CalibrationFile::device_image`) into the module, verified at every step, and never leaving it half-written.
//!
//! 1. Stage every parameter of the image (PARAM_SET).
//! 2. Read every staged value back and compare bit for bit.
//! 3. Commit with the image's CRC-32C; the module refuses a commit whose CRC does not match what it staged.
//! 4. Read every committed value back and check the stored CRC.
//!
//! Any NAK, timeout or mismatch before the commit discards the staged values, so the module keeps its
//! previous calibration; the error says so. The protocol makes the commit atomic on the device side.

use compassd_protocol::{ErrorCode, ParamBank, ParamId, ParamImage, PARAM_COUNT};
use thiserror::Error;

use crate::link::{DeviceLink, LinkError};

/// Why a write failed. The `Display` text says what state the module is left in.
#[derive(Debug, Clone, PartialEq, Error)]
pub enum WriteError {
    /// A step failed before the commit; the staged values were discarded.
    #[error("{step} failed; the staged values were discarded{discard}, the module keeps its previous calibration")]
    BeforeCommit {
        /// The step.
        step: String,
        /// Why.
        #[source]
        source: LinkError,
        /// Whether the discard itself worked (empty when it did).
        discard: String,
    },
    /// A staged value read back differs from what was written.
    #[error("parameter {id} read back as {got:#010x}, written {want:#010x}; the staged values were discarded, the module keeps its previous calibration")]
    ReadBackMismatch {
        /// Parameter id.
        id: u16,
        /// Bits written.
        want: u32,
        /// Bits read.
        got: u32,
    },
    /// The commit got no answer or was refused; the module keeps its previous calibration.
    #[error(
        "the commit failed{discard}; the module reports its previous calibration still in force"
    )]
    CommitFailed {
        /// Why.
        #[source]
        source: LinkError,
        /// Whether the discard after it worked (empty when it did).
        discard: String,
    },
    /// The module answered the commit with a failure status.
    #[error("the commit failed (status {status:?}{discard}); the module reports its previous calibration still in force")]
    CommitRefused {
        /// The status of COMMIT_DONE.
        status: ErrorCode,
        /// Whether the discard after it worked (empty when it did).
        discard: String,
    },
    /// After the commit, the module holds something other than what was written.
    #[error("after the commit the module holds {what}; its calibration is NOT the one computed: recalibrate, or factory-reset the module")]
    VerifyFailed {
        /// What differs.
        what: String,
    },
}

/// What a verified write did.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct WriteOutcome {
    /// Parameters written and verified.
    pub parameters: usize,
    /// CRC-32C of the image now committed.
    pub stored_crc: u32,
}

async fn discard_note(link: &mut DeviceLink) -> String {
    match link.discard().await {
        Ok(()) => String::new(),
        Err(e) => format!(" (the discard itself failed: {e}; a reset of the module drops them)"),
    }
}

/// Writes `image` into the module with the verified procedure above.
pub async fn write_image(
    link: &mut DeviceLink,
    image: &ParamImage,
) -> Result<WriteOutcome, WriteError> {
    let ids: Vec<ParamId> = (0..PARAM_COUNT as u16).map(ParamId).collect();
    let bits = |id: ParamId| image.get_bits(id).unwrap_or(0);
    for &id in &ids {
        if let Err(source) = link.param_set(id, bits(id)).await {
            let discard = discard_note(link).await;
            return Err(WriteError::BeforeCommit {
                step: format!("staging parameter {}", id.0),
                source,
                discard,
            });
        }
    }
    for &id in &ids {
        match link.param_get(id, ParamBank::Staged).await {
            Ok(got) if got == bits(id) => {}
            Ok(got) => {
                let _ = discard_note(link).await;
                return Err(WriteError::ReadBackMismatch {
                    id: id.0,
                    want: bits(id),
                    got,
                });
            }
            Err(source) => {
                let discard = discard_note(link).await;
                return Err(WriteError::BeforeCommit {
                    step: format!("reading back parameter {}", id.0),
                    source,
                    discard,
                });
            }
        }
    }
    let crc = image.crc32c();
    let done = match link.commit(crc).await {
        Ok(d) => d,
        Err(source) => {
            let discard = discard_note(link).await;
            return Err(WriteError::CommitFailed { source, discard });
        }
    };
    if done.status != ErrorCode::Ok {
        let discard = discard_note(link).await;
        return Err(WriteError::CommitRefused {
            status: done.status,
            discard,
        });
    }
    if done.stored_crc != crc {
        return Err(WriteError::VerifyFailed {
            what: format!(
                "an image with CRC {:#010x}, not {crc:#010x}",
                done.stored_crc
            ),
        });
    }
    for &id in &ids {
        match link.param_get(id, ParamBank::Committed).await {
            Ok(got) if got == bits(id) => {}
            Ok(got) => {
                return Err(WriteError::VerifyFailed {
                    what: format!("parameter {} = {got:#010x}, not {:#010x}", id.0, bits(id)),
                })
            }
            Err(e) => {
                return Err(WriteError::VerifyFailed {
                    what: format!("parameters that could not be read back ({e})"),
                })
            }
        }
    }
    Ok(WriteOutcome {
        parameters: ids.len(),
        stored_crc: crc,
    })
}
