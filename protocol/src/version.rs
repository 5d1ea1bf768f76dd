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
    /// The version this crate speaks: 1.1 (1.0 plus DEVICE_INFO's
    /// `supported_rates`, the reserved-bit rule and foreign-major frames;
    /// `docs/protocol.md` 6).
    pub const CURRENT: Version = Version::new(1, 1);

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
