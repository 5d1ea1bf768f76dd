//! Drives a host `Client` through a write-back against a "module" whose every
//! answer the fuzzer chooses: the right reply, a wrong value, a NAK, BUSY, a
//! duplicate, a replay of any earlier reply, silence, raw bytes, time
//! passing; each reply as a 1.1 module sends it (matched by kind) or as a 1.2
//! one (naming its request, protocol 3.1), the fuzzer's choice.
//!
//! The session's first sequence number comes from the input's first two
//! bytes (a host draws it at random, protocol 3), and the "module" can name
//! a sequence number from before it (a reply of an earlier session).
//!
//! Beyond "no panic": a write-back ends exactly once, even if the module
//! goes silent; whatever the answers, the client never reports the new
//! image under another CRC, nor "previous" for the image it wrote; and a
//! reply naming a sequence number the session never sent is counted as
//! another session's, never as this one's.
#![no_main]

use std::time::{Duration, Instant};

use compassd_protocol::{
    encode_as, Ack, Client, ClientConfig, CommitDone, Decoder, ErrorCode, Event, Header, Message,
    Nak, ParamId, ParamImage, ParamValue, Version, WriteOutcome,
};
use libfuzzer_sys::fuzz_target;

/// The module's answer to `command` (sent with `seq`), as chosen by `op`.
fn answer(command: &Message, seq: u16, op: u8, arg: u8, image: &ParamImage) -> Option<Message> {
    let t = command.msg_type();
    let value = |id: ParamId| {
        let bits = image.get_bits(id).unwrap_or(0);
        if op % 2 == 0 {
            bits
        } else {
            bits ^ u32::from(arg)
        }
    };
    Some(match (op % 8, command) {
        (0..=3, Message::ParamGet(g)) => Message::ParamValue(ParamValue {
            id: g.id,
            bank: g.bank,
            value_bits: value(g.id),
        }),
        (0..=3, Message::ParamCommit(c)) => Message::CommitDone(CommitDone {
            status: ErrorCode::from_u8(if op % 2 == 0 { 0 } else { arg % 11 }),
            stored_crc: if arg & 0x80 == 0 { c.image_crc } else { u32::from(arg) },
        }),
        (0..=3, _) => Message::Ack(Ack { msg_type: t, seq }),
        (4, _) => Message::Nak(Nak {
            msg_type: t,
            seq,
            code: ErrorCode::from_u8(arg % 12),
        }),
        (5, _) => Message::Nak(Nak { msg_type: t, seq, code: ErrorCode::Busy }),
        // An ACK for another sequence, which must not count.
        (6, _) => Message::Ack(Ack { msg_type: t, seq: seq.wrapping_add(u16::from(arg) + 1) }),
        _ => return None,
    })
}

fuzz_target!(|input: &[u8]| {
    let (first_seq, input) = match input {
        [a, b, rest @ ..] => (u16::from_le_bytes([*a, *b]), rest),
        _ => (1, input),
    };
    let t0 = Instant::now();
    let mut now = t0;
    let mut image = ParamImage::factory(1670.7, 100.0);
    let _ = image.set(ParamId::MAG_BIAS_X, 12.5);
    image.set_calibration_id(0xC0FF_EE01);
    let new_crc = image.crc32c();
    let mut client = Client::new(ClientConfig::default(), first_seq);
    let id = client.write_back(image, now);
    // What the module "received": the client's commands, decoded.
    let mut module_rx = Decoder::new();
    let mut last: Option<(Message, u16)> = None;
    let mut last_reply: Vec<u8> = Vec::new();
    // Every reply so far, for replays (a buffering link).
    let mut history: Vec<Vec<u8>> = Vec::new();
    let mut module_seq = 0u16;
    let mut outcomes = 0;
    // Raw bytes can leave the client's decoder inside a false frame, which may swallow the next reply's
    // bytes until it resynchronises: after them a reply is not sure to be decoded when it is fed.
    let mut raw_fed = false;
    let check = |client: &mut Client, outcomes: &mut u32| {
        while let Some(event) = client.poll_event() {
            if let Event::WriteBack { id: got, outcome, .. } = event {
                assert_eq!(got, id);
                *outcomes += 1;
                match outcome {
                    WriteOutcome::NewInForce { crc, .. } => assert_eq!(crc, new_crc),
                    WriteOutcome::PreviousInForce { crc, .. } => assert_ne!(crc, new_crc),
                    WriteOutcome::Unknown { .. } => {}
                }
            }
        }
        assert!(*outcomes <= 1, "two outcomes");
    };
    for step in input.chunks(2) {
        let (op, arg) = (step[0], step.get(1).copied().unwrap_or(0));
        while let Some(bytes) = client.poll_transmit() {
            for frame in module_rx.feed(&bytes).flatten() {
                last = Some((frame.message, frame.header.seq));
            }
        }
        check(&mut client, &mut outcomes);
        match op >> 4 {
            // Time passes: up to 1 s.
            0..=2 => {
                now += Duration::from_millis(u64::from(arg) * 4);
                client.handle_timeout(now);
            }
            // The previous reply again (a duplicate).
            3 => client.handle_bytes(&last_reply.clone(), now),
            // Raw bytes.
            4 => {
                raw_fed = true;
                client.handle_bytes(&[0xC0, 0x4D, arg, op], now);
            }
            // Any earlier reply again (a replay), alone or several in a burst.
            5 if !history.is_empty() => {
                let n = 1 + usize::from(op & 0x07);
                let from = usize::from(arg) % history.len();
                let burst: Vec<u8> = history.iter().cycle().skip(from).take(n).flatten().copied().collect();
                client.handle_bytes(&burst, now);
            }
            // An answer to the last command.
            _ => {
                if let Some((command, seq)) = &last {
                    if let Some(reply) = answer(command, *seq, op, arg, &image) {
                        let mut bytes = Vec::new();
                        // Bit 3: a 1.2 module names the request (bit 6 of arg: a wrong one;
                        // with bit 5 too, one from before this session's first).
                        let encoded = if op & 0x08 != 0 {
                            let named = if arg & 0x60 == 0x60 {
                                first_seq.wrapping_sub(1 + u16::from(arg & 0x1F))
                            } else if arg & 0x40 != 0 {
                                seq.wrapping_add(1)
                            } else {
                                *seq
                            };
                            encode_as(Version::new(1, 2), Header::REPLY, named, &reply, &mut bytes)
                        } else {
                            module_seq = module_seq.wrapping_add(1);
                            encode_as(Version::new(1, 1), 0, module_seq, &reply, &mut bytes)
                        };
                        if encoded.is_ok() {
                            let before = client.link_faults().other_session;
                            client.handle_bytes(&bytes, now);
                            // A name from before the session (and not reached by wrapping
                            // around: fewer than 65 000 frames sent) is another session's.
                            if op & 0x08 != 0 && arg & 0x60 == 0x60 && !raw_fed {
                                assert_eq!(client.link_faults().other_session, before + 1);
                            }
                            history.push(bytes.clone());
                            last_reply = bytes;
                        }
                    }
                }
            }
        }
    }
    // The module goes silent: every retry runs out and the write-back ends.
    for _ in 0..100_000 {
        while client.poll_transmit().is_some() {}
        let Some(deadline) = client.poll_timeout() else { break };
        assert!(deadline >= t0);
        now = now.max(deadline);
        client.handle_timeout(now);
    }
    check(&mut client, &mut outcomes);
    assert_eq!(outcomes, 1, "a write-back must end exactly once");
    assert!(client.is_idle());
});
