//! Test helpers that deliberately do NOT use the crate's encoder or CRC
//! tables: frames are laid out by hand from the spec and checked with
//! bit-at-a-time CRCs, so an error in the crate cannot hide itself.

#![allow(dead_code, unreachable_pub)]

pub const SYNC: [u8; 2] = [0xC0, 0x4D];
pub const VERSION_1_0: u8 = 0x10;
pub const VERSION_1_1: u8 = 0x11;
/// The version the crate's encoder writes (1.2: replies name their request).
pub const VERSION_1_2: u8 = 0x12;

pub const T_ACK: u8 = 0x01;
pub const T_NAK: u8 = 0x02;
pub const T_DEVICE_INFO_REQUEST: u8 = 0x10;
pub const T_DEVICE_INFO: u8 = 0x11;
pub const T_STREAM_CONTROL: u8 = 0x20;
pub const T_PARAM_SET: u8 = 0x30;
pub const T_PARAM_GET: u8 = 0x31;
pub const T_PARAM_VALUE: u8 = 0x32;
pub const T_PARAM_COMMIT: u8 = 0x33;
pub const T_COMMIT_DONE: u8 = 0x34;
pub const T_PARAM_DISCARD: u8 = 0x35;
pub const T_FACTORY_RESET: u8 = 0x36;
pub const T_SAMPLE: u8 = 0x40;
pub const T_HEADING: u8 = 0x41;
pub const T_STATUS: u8 = 0x50;

/// CRC-16/XMODEM, bitwise: poly 0x1021, init 0, no reflection, no xorout.
pub fn crc16_xmodem(data: &[u8]) -> u16 {
    let mut crc: u16 = 0;
    for &b in data {
        crc ^= u16::from(b) << 8;
        for _ in 0..8 {
            crc = if crc & 0x8000 != 0 {
                (crc << 1) ^ 0x1021
            } else {
                crc << 1
            };
        }
    }
    crc
}

/// CRC-32C (Castagnoli), bitwise, reflected: poly 0x82F63B78, init/xorout !0.
pub fn crc32c(data: &[u8]) -> u32 {
    let mut crc: u32 = !0;
    for &b in data {
        crc ^= u32::from(b);
        for _ in 0..8 {
            crc = if crc & 1 != 0 {
                (crc >> 1) ^ 0x82F6_3B78
            } else {
                crc >> 1
            };
        }
    }
    !crc
}

/// Full frame with an explicit version, type, flags and sequence.
pub fn raw_frame(version: u8, msg_type: u8, flags: u8, seq: u16, payload: &[u8]) -> Vec<u8> {
    let len = u16::try_from(payload.len()).expect("test payload fits u16");
    let mut covered = vec![version, msg_type, flags];
    covered.extend_from_slice(&seq.to_le_bytes());
    covered.extend_from_slice(&len.to_le_bytes());
    covered.extend_from_slice(payload);
    let crc = crc16_xmodem(&covered);
    let mut out = SYNC.to_vec();
    out.extend_from_slice(&covered);
    out.extend_from_slice(&crc.to_le_bytes());
    out
}

/// Version-1.1 frame (what the crate's encoder writes) with no flags.
pub fn frame(msg_type: u8, seq: u16, payload: &[u8]) -> Vec<u8> {
    raw_frame(VERSION_1_2, msg_type, 0, seq, payload)
}

/// Little-endian payload writer, independent of the crate's.
#[derive(Default)]
pub struct Payload(pub Vec<u8>);

impl Payload {
    pub fn u8(mut self, v: u8) -> Self {
        self.0.push(v);
        self
    }
    pub fn u16(mut self, v: u16) -> Self {
        self.0.extend_from_slice(&v.to_le_bytes());
        self
    }
    pub fn i16(mut self, v: i16) -> Self {
        self.0.extend_from_slice(&v.to_le_bytes());
        self
    }
    pub fn u32(mut self, v: u32) -> Self {
        self.0.extend_from_slice(&v.to_le_bytes());
        self
    }
    pub fn f32(mut self, v: f32) -> Self {
        self.0.extend_from_slice(&v.to_le_bytes());
        self
    }
    pub fn bytes(mut self, v: &[u8]) -> Self {
        self.0.extend_from_slice(v);
        self
    }
}

/// The fields of a SAMPLE, in wire order.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct SampleFields {
    pub timestamp_us: u32,
    pub counter: u32,
    pub accel: [i16; 3],
    pub set: [i16; 3],
    pub reset: [i16; 3],
    pub temperature: i16,
    pub status: u16,
}

impl SampleFields {
    pub fn example(counter: u32) -> Self {
        Self {
            timestamp_us: counter.wrapping_mul(10_000),
            counter,
            accel: [12, -34, 16_384],
            set: [1200, -800, 2100],
            reset: [-1100, 900, -1900],
            temperature: 2345,
            status: 0x0010,
        }
    }

    pub fn payload(&self) -> Vec<u8> {
        let mut p = Payload::default().u32(self.timestamp_us).u32(self.counter);
        for v in self.accel.iter().chain(&self.set).chain(&self.reset) {
            p = p.i16(*v);
        }
        p.i16(self.temperature).u16(self.status).0
    }

    /// A complete SAMPLE frame with sequence = counter (truncated).
    pub fn frame(&self) -> Vec<u8> {
        frame(T_SAMPLE, self.counter as u16, &self.payload())
    }
}

pub fn parse_hex(text: &str) -> Vec<u8> {
    let digits: Vec<u8> = text.bytes().filter(|b| b.is_ascii_hexdigit()).collect();
    assert!(
        digits.len() % 2 == 0,
        "odd number of hex digits in {text:?}"
    );
    digits
        .chunks(2)
        .map(|p| {
            let s = std::str::from_utf8(p).expect("ascii");
            u8::from_str_radix(s, 16).expect("hex digit")
        })
        .collect()
}
