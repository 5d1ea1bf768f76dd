//! A module emulator written from `docs/protocol.md` (3, 4, 5.5) for the
//! client tests: two banks, an atomic commit that takes `write_time`, NAK
//! BUSY to writes while it is being written, and the receiver's idle flush.

#![allow(dead_code, unreachable_pub, clippy::unwrap_used)]

use std::time::{Duration, Instant};

use compassd_protocol::{
    encode_as, Ack, CommitDone, Decoder, DeviceInfo, ErrorCode, FirmwareVersion, Header, Message,
    Nak, ParamBank, ParamImage, ParamValue, RateSet, Version, PARAM_COUNT, PARAM_SCHEMA_VERSION,
};

/// A module as the spec describes it: two banks, an atomic commit that takes
/// `write_time`, and NAK BUSY to writes while it is being written.
pub struct Module {
    pub decoder: Decoder,
    seq: u16,
    pub committed: ParamImage,
    staged: ParamImage,
    /// A commit being written: when it completes, and the image.
    pub writing: Option<(Instant, ParamImage)>,
    write_time: Duration,
    /// Ids whose PARAM_SET is refused (a write-protected slot, for tests).
    pub refuse: Option<(u16, ErrorCode)>,
    /// Stops answering (and writing) from this time on.
    pub dies_at: Option<Instant>,
    /// The protocol it speaks: 1.2 names the request in every reply (`docs/protocol.md` 3.1).
    pub protocol: Version,
    /// The sequence of the PARAM_COMMIT being written.
    commit_seq: u16,
}

impl Module {
    pub fn new(write_time: Duration) -> Self {
        let mut committed = ParamImage::factory(1670.7, 100.0);
        committed.set_calibration_id(0x1111_1111);
        Self {
            decoder: Decoder::new(),
            seq: 0,
            committed,
            staged: committed,
            writing: None,
            write_time,
            refuse: None,
            dies_at: None,
            protocol: Version::CURRENT,
            commit_seq: 0,
        }
    }

    /// The same module on firmware of an older minor (no request named in replies).
    pub fn speaking(mut self, protocol: Version) -> Self {
        self.protocol = protocol;
        self
    }

    fn dead(&self, now: Instant) -> bool {
        self.dies_at.is_some_and(|t| now >= t)
    }

    /// The reply to the command sent with `request_seq`.
    fn frame(&mut self, m: &Message, request_seq: u16) -> Vec<u8> {
        let mut out = Vec::new();
        if self.protocol.names_requests() {
            encode_as(self.protocol, Header::REPLY, request_seq, m, &mut out).unwrap();
        } else {
            self.seq = self.seq.wrapping_add(1);
            encode_as(self.protocol, 0, self.seq, m, &mut out).unwrap();
        }
        out
    }

    pub fn next_deadline(&self) -> Option<Instant> {
        self.writing.map(|(t, _)| t)
    }

    /// Completes a write that is due; returns its COMMIT_DONE.
    pub fn poll(&mut self, now: Instant) -> Vec<Vec<u8>> {
        match self.writing {
            Some((t, image)) if now >= t => {
                self.writing = None;
                if self.dead(now) {
                    return Vec::new();
                }
                self.committed = image;
                let done = Message::CommitDone(CommitDone {
                    status: ErrorCode::Ok,
                    stored_crc: image.crc32c(),
                });
                vec![self.frame(&done, self.commit_seq)]
            }
            _ => Vec::new(),
        }
    }

    pub fn handle_bytes(&mut self, bytes: &[u8], now: Instant) -> Vec<Vec<u8>> {
        if self.dead(now) {
            return Vec::new();
        }
        let mut out = Vec::new();
        let frames: Vec<_> = self.decoder.handle_bytes(bytes, now).collect();
        for item in frames {
            let Ok(frame) = item else { continue };
            let (t, seq) = (frame.header.msg_type, frame.header.seq);
            let ack = Message::Ack(Ack { msg_type: t, seq });
            let nak = |code| {
                Message::Nak(Nak {
                    msg_type: t,
                    seq,
                    code,
                })
            };
            let busy = self.writing.is_some();
            let reply = match frame.message {
                Message::DeviceInfoRequest => Message::DeviceInfo(DeviceInfo {
                    model: DeviceInfo::model_field("EMU"),
                    serial: 7,
                    firmware: FirmwareVersion {
                        major: 1,
                        minor: 0,
                        patch: 0,
                    },
                    protocol_version: self.protocol,
                    accel_counts_per_ms2: 1670.7,
                    mag_counts_per_ut: 100.0,
                    param_schema_version: PARAM_SCHEMA_VERSION,
                    param_count: PARAM_COUNT as u16,
                    supported_rates: Some(RateSet::from_hz(&[50])),
                }),
                _ if busy
                    && matches!(
                        frame.message,
                        Message::ParamSet(_)
                            | Message::ParamCommit(_)
                            | Message::ParamDiscard
                            | Message::FactoryReset(_)
                    ) =>
                {
                    nak(ErrorCode::Busy)
                }
                Message::ParamSet(p) => match self.refuse {
                    Some((id, code)) if id == p.id.0 => nak(code),
                    _ => match self.staged.set_bits(p.id, p.value_bits) {
                        Ok(()) => ack,
                        Err(code) => nak(code),
                    },
                },
                Message::ParamGet(g) => {
                    let bank = match g.bank {
                        ParamBank::Staged => &self.staged,
                        ParamBank::Committed => &self.committed,
                        ParamBank::Other(_) => {
                            out.push(self.frame(&nak(ErrorCode::InvalidArgument), seq));
                            continue;
                        }
                    };
                    match bank.get_bits(g.id) {
                        Some(value_bits) => Message::ParamValue(ParamValue {
                            id: g.id,
                            bank: g.bank,
                            value_bits,
                        }),
                        None => nak(ErrorCode::UnknownParam),
                    }
                }
                Message::ParamCommit(c) => {
                    if c.image_crc != self.staged.crc32c() {
                        nak(ErrorCode::CrcMismatch)
                    } else {
                        // COMMIT_DONE comes when the write is done.
                        self.writing = Some((now + self.write_time, self.staged));
                        self.commit_seq = seq;
                        continue;
                    }
                }
                Message::ParamDiscard => {
                    self.staged = self.committed;
                    ack
                }
                Message::StreamControl(_) => ack,
                _ => nak(ErrorCode::UnknownMessage),
            };
            out.push(self.frame(&reply, seq));
        }
        out
    }
}

/// SplitMix64, for seeded random faults.
pub struct Rng(pub u64);

impl Rng {
    pub fn next(&mut self) -> u64 {
        self.0 = self.0.wrapping_add(0x9E37_79B9_7F4A_7C15);
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        z ^ (z >> 31)
    }

    pub fn unit(&mut self) -> f64 {
        (self.next() >> 11) as f64 / (1u64 << 53) as f64
    }
}
