#!/usr/bin/env python3
"""Independent decoder of the compassd wire protocol, written from docs/protocol.md alone.

Reads a serial device (opened as a plain file, raw mode via termios) or stdin, decodes frames for a number
of seconds or frames, and prints counts per message type and the receive errors. Exits 0 only if it saw at
least one valid SAMPLE frame and no CRC error, so it doubles as a conformance check of any device or
simulator:

    python3 tools/decode_frames.py --device /dev/pts/7 --frames 200
    compassd simulate ... | ...            # or any byte stream:  cat capture.bin | decode_frames.py

Python 3 standard library only; its CRC-16/XMODEM is its own (spec section 2).
"""

import argparse
import os
import select
import struct
import sys
import termios
import time
import tty

SYNC = b"\xc0\x4d"
HEADER_LEN = 7  # version .. payload length, covered by the CRC
FRAME_OVERHEAD = 11  # sync + header + CRC
MAX_PAYLOAD = 512
OWN_MAJOR, OWN_MINOR = 1, 1  # protocol 1.1
IDLE_TIMEOUT_S = 0.050  # T_idle, section 2.2

# Section 4: code -> (name, minimum payload length)
TYPES = {
    0x01: ("ACK", 3),
    0x02: ("NAK", 4),
    0x10: ("DEVICE_INFO_REQUEST", 0),
    0x11: ("DEVICE_INFO", 36),  # 38 from 1.1 (supported_rates)
    0x20: ("STREAM_CONTROL", 4),
    0x30: ("PARAM_SET", 6),
    0x31: ("PARAM_GET", 3),
    0x32: ("PARAM_VALUE", 7),
    0x33: ("PARAM_COMMIT", 4),
    0x34: ("COMMIT_DONE", 5),
    0x35: ("PARAM_DISCARD", 0),
    0x36: ("FACTORY_RESET", 4),
    0x40: ("SAMPLE", 30),
    0x41: ("HEADING", 22),
    0x50: ("STATUS", 21),
}


# Section 2.3: bits reserved in 1.0 and 1.1, per message type: (payload offset, field size, reserved mask).
RESERVED = {
    0x40: (28, 2, 0xFF80),  # SAMPLE status bits 7-15
    0x41: (20, 2, 0xFFE0),  # HEADING flags bits 5-15
    0x20: (1, 1, 0xFC),  # STREAM_CONTROL streams bits 2-7
}

# Section 4.4: supported_rates bit i -> Hz.
RATE_TABLE = (1, 2, 5, 10, 20, 25, 40, 50, 80, 100, 125, 200, 250, 400, 500, 1000)


def crc16_xmodem(data: bytes) -> int:
    """CRC-16/XMODEM: poly 0x1021, init 0, not reflected, no final XOR (check 0x31C3)."""
    crc = 0
    for byte in data:
        crc ^= byte << 8
        for _ in range(8):
            crc = ((crc << 1) ^ 0x1021) if crc & 0x8000 else (crc << 1)
            crc &= 0xFFFF
    return crc


assert crc16_xmodem(b"123456789") == 0x31C3


class Decoder:
    """The resynchronising receiver of section 2.1: a rejected candidate drops only its first byte.

    With a time passed to feed() it also applies the idle flush of section 2.2."""

    def __init__(self):
        self.buf = bytearray()
        self.counts = {}
        self.bad_crc = 0
        self.bad_version = 0
        self.unsupported_version = 0  # CRC-valid frames of the next major (a genuine foreign peer)
        self.reserved_bits = 0
        self.idle_flushes = 0
        self.last_rx = None
        self.payload_too_long = 0
        self.payload_too_short = 0
        self.bytes_skipped = 0
        self.samples = []  # (timestamp_us, counter) of the last few SAMPLEs, for the gap check
        self.sample_gaps = 0
        self.last_counter = None

    def frames_ok(self) -> int:
        return sum(self.counts.values())

    def feed(self, data: bytes, now=None):
        """Appends bytes received at time `now` (seconds, or None for untimed input) and returns the valid
        frames found, as (msg_type, seq, payload)."""
        out = []
        if now is not None and self.last_rx is not None and now - self.last_rx >= IDLE_TIMEOUT_S:
            out += self.flush_idle()
        if now is not None and data:
            self.last_rx = now
        self.buf += data
        return out + self._scan()

    def flush_idle(self):
        """Section 2.2: after an idle gap every incomplete candidate is false; rescan past each one."""
        out = self._scan()
        while self.buf:
            self.idle_flushes += 1
            self._reject()
            out += self._scan()
        return out

    def _scan(self):
        out = []
        while True:
            start = self.buf.find(SYNC)
            if start < 0:
                # Keep a lone trailing C0: its partner may come with the next read.
                keep = 1 if self.buf.endswith(SYNC[:1]) else 0
                self.bytes_skipped += len(self.buf) - keep
                del self.buf[: len(self.buf) - keep]
                return out
            self.bytes_skipped += start
            del self.buf[:start]
            if len(self.buf) < 9:
                return out
            version, msg_type, flags, seq, length = struct.unpack_from("<BBBHH", self.buf, 2)
            major, minor = version >> 4, version & 15
            if not 1 <= major <= OWN_MAJOR + 1:
                self.bad_version += 1
                self._reject()
                continue
            if length > MAX_PAYLOAD:
                self.payload_too_long += 1
                self._reject()
                continue
            total = length + FRAME_OVERHEAD
            if len(self.buf) < total:
                return out
            (received,) = struct.unpack_from("<H", self.buf, total - 2)
            if crc16_xmodem(bytes(self.buf[2 : total - 2])) != received:
                self.bad_crc += 1
                self._reject()
                continue
            payload = bytes(self.buf[9 : total - 2])
            if major != OWN_MAJOR:
                # Genuine frame of another major (section 6): consumed whole and reported.
                self.unsupported_version += 1
                self.bytes_skipped += total
                del self.buf[:total]
                continue
            if minor <= OWN_MINOR and (flags != 0 or self._reserved(msg_type, payload)):
                self.reserved_bits += 1
                self._reject()
                continue
            del self.buf[:total]
            known = TYPES.get(msg_type)
            if known is not None and len(payload) < known[1]:
                self.payload_too_short += 1
                self.bytes_skipped += total
                continue
            name = known[0] if known else "UNKNOWN_0x%02X" % msg_type
            self.counts[name] = self.counts.get(name, 0) + 1
            if msg_type == 0x40:
                self._sample(payload)
            out.append((msg_type, seq, payload))

    @staticmethod
    def _reserved(msg_type: int, payload: bytes) -> bool:
        rule = RESERVED.get(msg_type)
        if rule is None:
            return False
        offset, size, mask = rule
        if len(payload) < offset + size:
            return False  # too short: counted as such below
        value = int.from_bytes(payload[offset : offset + size], "little")
        return value & mask != 0

    def _reject(self):
        self.bytes_skipped += 1
        del self.buf[:1]

    def _sample(self, payload: bytes):
        _ts, counter = struct.unpack_from("<II", payload, 0)
        if self.last_counter is not None and counter != (self.last_counter + 1) & 0xFFFFFFFF:
            self.sample_gaps += 1
        self.last_counter = counter


def describe(msg_type: int, payload: bytes) -> str:
    """One-line rendering of the messages a device sends (for --verbose)."""
    if msg_type == 0x40:
        ts, counter, ax, ay, az, sx, sy, sz, rx, ry, rz, temp, status = struct.unpack_from(
            "<II3h3h3hhH", payload
        )
        return "SAMPLE t=%.6f n=%d accel=(%d,%d,%d) set=(%d,%d,%d) reset=(%d,%d,%d) %.2fC status=0x%04x" % (
            ts / 1e6, counter, ax, ay, az, sx, sy, sz, rx, ry, rz, temp / 100.0, status
        )
    if msg_type == 0x41:
        ts, counter, hdg, thdg, roll, pitch, field, dip, flags = struct.unpack_from("<IIHHhhHhH", payload)
        true = "unknown" if thdg == 0xFFFF else "%.2f" % (thdg / 100.0)
        return "HEADING t=%.6f n=%d heading=%.2f true=%s roll=%.2f pitch=%.2f field=%.2fuT dip=%.2f flags=0x%04x" % (
            ts / 1e6, counter, hdg / 100.0, true, roll / 100.0, pitch / 100.0, field / 100.0, dip / 100.0, flags
        )
    if msg_type == 0x50:
        err, up, ok, bad, framing, dropped = struct.unpack_from("<BIIIII", payload)
        return "STATUS error=%d uptime=%ds rx_ok=%d rx_bad_crc=%d rx_framing=%d dropped=%d" % (
            err, up, ok, bad, framing, dropped
        )
    if msg_type == 0x11:
        model = payload[:16].split(b"\0", 1)[0].decode("ascii", "replace")
        serial, fmaj, fmin, fpat, proto, acc, mag, schema, count = struct.unpack_from("<IBBBBffHH", payload, 16)
        rates = "unknown"  # a 1.0 device: the field is absent
        if len(payload) >= 38:
            (mask,) = struct.unpack_from("<H", payload, 36)
            rates = ",".join(str(hz) for i, hz in enumerate(RATE_TABLE) if mask >> i & 1) or "unknown"
        return "DEVICE_INFO model=%s serial=%d fw=%d.%d.%d protocol=%d.%d accel=%.1f mag=%.1f schema=%d params=%d rates=%s" % (
            model, serial, fmaj, fmin, fpat, proto >> 4, proto & 15, acc, mag, schema, count, rates
        )
    name = TYPES.get(msg_type, ("UNKNOWN_0x%02X" % msg_type, 0))[0]
    return "%s %s" % (name, payload.hex())


def open_input(device):
    """A file descriptor to read: the device in raw mode (spec: 8 data bits, no processing), or stdin."""
    if device is None:
        return sys.stdin.fileno(), None
    fd = os.open(device, os.O_RDWR | os.O_NOCTTY | os.O_NONBLOCK)
    saved = None
    if os.isatty(fd):
        saved = termios.tcgetattr(fd)
        tty.setraw(fd, termios.TCSANOW)
    return fd, saved


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--device", help="serial device path (default: read stdin)")
    ap.add_argument("--frames", type=int, default=0, help="stop after this many valid frames")
    ap.add_argument("--seconds", type=float, default=0.0, help="stop after this many seconds")
    ap.add_argument("--request-info", action="store_true", help="send DEVICE_INFO_REQUEST first")
    ap.add_argument("-v", "--verbose", action="store_true", help="print every frame")
    args = ap.parse_args(argv)
    if args.frames <= 0 and args.seconds <= 0:
        args.seconds = 5.0

    fd, saved = open_input(args.device)
    dec = Decoder()
    deadline = time.monotonic() + args.seconds if args.seconds > 0 else None
    try:
        if args.request_info and args.device is not None:
            header = struct.pack("<BBBHH", OWN_MAJOR << 4 | OWN_MINOR, 0x10, 0, 1, 0)
            os.write(fd, SYNC + header + struct.pack("<H", crc16_xmodem(header)))
        while True:
            if args.frames > 0 and dec.frames_ok() >= args.frames:
                break
            timeout = 1.0
            if deadline is not None:
                timeout = deadline - time.monotonic()
                if timeout <= 0:
                    break
            if dec.buf and dec.last_rx is not None:
                timeout = min(timeout, max(0.0, dec.last_rx + IDLE_TIMEOUT_S - time.monotonic()))
            ready, _, _ = select.select([fd], [], [], timeout)
            if not ready:
                if dec.buf and dec.last_rx is not None and time.monotonic() - dec.last_rx >= IDLE_TIMEOUT_S:
                    for msg_type, seq, payload in dec.flush_idle():
                        if args.verbose:
                            print("seq=%5d %s" % (seq, describe(msg_type, payload)))
                continue
            try:
                data = os.read(fd, 4096)
            except BlockingIOError:
                continue
            if not data:
                break  # end of stdin
            for msg_type, seq, payload in dec.feed(data, time.monotonic()):
                if args.verbose:
                    print("seq=%5d %s" % (seq, describe(msg_type, payload)))
    except KeyboardInterrupt:
        pass
    finally:
        if saved is not None:
            termios.tcsetattr(fd, termios.TCSANOW, saved)
        if args.device is not None:
            os.close(fd)

    for name in sorted(dec.counts):
        print("%-20s %d" % (name, dec.counts[name]))
    print("frames_ok            %d" % dec.frames_ok())
    print("bad_crc              %d" % dec.bad_crc)
    print("bad_version          %d" % dec.bad_version)
    print("unsupported_version  %d" % dec.unsupported_version)
    print("reserved_bits        %d" % dec.reserved_bits)
    print("idle_flushes         %d" % dec.idle_flushes)
    print("payload_too_long     %d" % dec.payload_too_long)
    print("payload_too_short    %d" % dec.payload_too_short)
    print("bytes_skipped        %d" % dec.bytes_skipped)
    print("sample_counter_gaps  %d" % dec.sample_gaps)
    ok = dec.counts.get("SAMPLE", 0) > 0 and dec.bad_crc == 0
    print("result               %s" % ("OK" if ok else "FAIL"))
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
