//! The wire's error code: NAK reasons and COMMIT_DONE status.
//!
//! It sits at the bottom of the crate because two layers speak it: the
//! parameter schema answers a PARAM_SET validation with it, and the
//! messages carry it. Keeping it here lets `params` and `message` both use
//! it without either depending on the other's internals.

use crate::macros::code_enum;

code_enum! {
    /// Reason code in NAK and status in COMMIT_DONE.
    ErrorCode {
        /// Success (only meaningful in COMMIT_DONE).
        Ok = 0,
        /// The message type is not implemented by the receiver.
        UnknownMessage = 1,
        /// Payload shorter than the type requires, or a field is malformed.
        MalformedPayload = 2,
        /// Parameter id not in the device's schema.
        UnknownParam = 3,
        /// Parameter value outside its schema range.
        OutOfRange = 4,
        /// Device cannot do this now (e.g. a commit is being written).
        Busy = 5,
        /// Parameters are write-protected (hardware strap or lock).
        WriteProtected = 6,
        /// PARAM_COMMIT's CRC does not match the staged image.
        CrcMismatch = 7,
        /// A field holds a value that is not allowed (bad command, bad key).
        InvalidArgument = 8,
        /// Non-volatile storage failed; the previous image is still in force.
        StorageFailure = 9,
        /// The frame's protocol version is not supported.
        UnsupportedVersion = 10,
    }
}
