//! The protocol version byte, shared by the frame header and DEVICE_INFO.
//!
//! Its own module at the bottom of the crate because both the framing layer
//! and the message layer carry it, and the framing layer sits above the
//! messages (a frame holds a message).

/// Protocol version byte: major in the high nibble, minor in the low nibble.
///
/// A different major version means the framing or a message layout changed
/// incompatibly; a higher minor version only adds messages, fields at the
/// end of payloads or flag bits, all of which an older receiver ignores.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub struct Version(pub u8);

impl Version {
    /// The version this crate speaks: 1.2 (1.1 plus replies that name their
    /// request and the STATUS request; 1.1 added DEVICE_INFO's
    /// `supported_rates`, the reserved-bit rule and foreign-major frames;
    /// `docs/protocol.md` 6).
    pub const CURRENT: Version = Version::new(1, 2);

    /// Builds a version byte; `major` and `minor` are truncated to 4 bits.
    pub const fn new(major: u8, minor: u8) -> Self {
        Version(((major & 0x0F) << 4) | (minor & 0x0F))
    }

    pub const fn major(self) -> u8 {
        self.0 >> 4
    }

    pub const fn minor(self) -> u8 {
        self.0 & 0x0F
    }

    /// Whether a receiver of this crate's major can meet frames of this
    /// version at all: majors 1 up to one beyond its own (spec 6). A
    /// candidate with any other version byte is noise and is rejected from
    /// the header alone, before waiting for its payload; one of a recognised
    /// foreign major is CRC-checked, so a genuine peer that speaks the next
    /// major is told apart from noise.
    pub const fn is_recognised(self) -> bool {
        self.major() >= 1 && self.major() <= Self::CURRENT.major() + 1
    }

    /// Whether a frame of this version may carry the header flag
    /// [`Header::REPLY`](crate::Header::REPLY) (1.2 and later minors of major 1).
    pub const fn names_requests(self) -> bool {
        self.major() == 1 && self.minor() >= 2
    }

    /// The header flag bits defined in a frame of this version: a receiver
    /// rejects any other bit in a frame of a minor it knows (spec 2.3).
    pub const fn defined_header_flags(self) -> u8 {
        if self.names_requests() {
            0x01
        } else {
            0
        }
    }

    /// Whether frames of this version can be decoded by this crate.
    pub const fn is_supported(self) -> bool {
        self.major() == Self::CURRENT.major()
    }
}

impl std::fmt::Display for Version {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "{}.{}", self.major(), self.minor())
    }
}
