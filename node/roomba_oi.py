"""The iRobot Roomba Open Interface (OI): opcodes, command bytes, and the sensor stream.

Pure: no port, no clock. The serial driver (:mod:`remmerg.node.roomba`) and the
Roomba emulator (``remmerg emulator``) both speak through this module.

Serial: 115200 baud, 8 data bits, no parity, 1 stop bit, no flow control.
Commands used (opcode, data bytes): Start 128 (-> Passive), Safe 131, Full 132,
Drive Direct 145 ([right mm/s][left mm/s], signed 16-bit, high byte first,
-500 .. 500), Stream 148 ([n][id 1]..[id n]), Pause/Resume Stream 150 ([0|1]),
Stop 173 (-> Off).

The stream: every 15 ms the robot sends ``[19][n-bytes][id 1][data 1]..[id k]
[data k][checksum]``, where n-bytes counts the bytes between itself and the
checksum and the checksum makes the low byte of the sum of all bytes, header
included, zero. Streamed packets: 7 bumps & wheel drops (1 byte; bit 0 bump
right, 1 bump left, 2 wheel drop right, 3 wheel drop left), 45 light bumper
(1 byte, bit 0 left .. bit 5 right), 43 / 44 left / right encoder counts
(2 bytes, signed 16-bit cumulative counts that roll over; only deltas modulo
65536 are meaningful), 35 OI mode (1 byte: 0 Off, 1 Passive, 2 Safe, 3 Full).

:func:`encode_frame` writes a stream frame (the robot's side), :class:`StreamParser`
finds the valid ones in a noisy byte stream; :func:`drive_direct_command` and
:func:`stream_command` build commands; :func:`counts_delta` is the roll-over-safe
difference of two encoder readings.
"""

from __future__ import annotations

import struct
from collections.abc import Sequence
from dataclasses import dataclass

__all__ = [
    "BAUD", "STREAM_HEADER", "STREAM_PACKETS", "PACKET_SIZES", "OIMode", "Opcode",
    "SensorFrame", "ParserStats", "StreamParser",
    "encode_frame", "drive_direct_command", "stream_command", "counts_delta",
]

BAUD = 115200
STREAM_HEADER = 19
#: Packets the driver streams, in this order.
STREAM_PACKETS: tuple[int, ...] = (7, 45, 43, 44, 35)
#: Data bytes of each packet the driver understands.
PACKET_SIZES: dict[int, int] = {7: 1, 35: 1, 43: 2, 44: 2, 45: 1}
#: Largest valid value of each one-byte packet (spare bits are always clear):
#: 7 bumps + wheel drops use bits 0-3, 45 the six light bumpers bits 0-5, 35 the OI
#: mode is 0 (off) .. 3 (full).
VALUE_MAX: dict[int, int] = {7: 0x0F, 45: 0x3F, 35: 3}


class Opcode:
    """OI opcodes used here."""

    START = 128
    BAUD = 129
    SAFE = 131
    FULL = 132
    DRIVE = 137
    SENSORS = 142
    DRIVE_DIRECT = 145
    STREAM = 148
    QUERY_LIST = 149
    PAUSE_RESUME_STREAM = 150
    STOP = 173


class OIMode:
    """Values of packet 35."""

    OFF = 0
    PASSIVE = 1
    SAFE = 2
    FULL = 3
    NAMES = {0: "off", 1: "passive", 2: "safe", 3: "full"}


# -- wire encoding ------------------------------------------------------------------

def _checksum(body: bytes) -> int:
    return (-sum(body)) & 0xFF


def encode_frame(values: dict[int, int], packet_ids: Sequence[int] = STREAM_PACKETS) -> bytes:
    """Encode one stream frame (what the robot sends); used by the emulator and tests.

    Two-byte packets take any integer and are sent modulo 65536 (two's complement).
    """
    payload = bytearray()
    for pid in packet_ids:
        v = int(values[pid])
        payload.append(pid)
        payload += (v & 0xFFFF).to_bytes(2, "big") if PACKET_SIZES[pid] == 2 else bytes([v & 0xFF])
    body = bytes([STREAM_HEADER, len(payload)]) + bytes(payload)
    return body + bytes([_checksum(body)])


def drive_direct_command(left_mm_s: float, right_mm_s: float, limit: float = 500.0) -> bytes:
    """Drive Direct (145): the right wheel's velocity comes first on the wire."""
    lim = int(min(500.0, abs(limit)))

    def clamp(v: float) -> int:
        return max(-lim, min(lim, int(round(v))))

    return struct.pack(">Bhh", Opcode.DRIVE_DIRECT, clamp(right_mm_s), clamp(left_mm_s))


def stream_command(packet_ids: Sequence[int] = STREAM_PACKETS) -> bytes:
    """Stream (148) of the given packets."""
    return bytes([Opcode.STREAM, len(packet_ids), *packet_ids])


def counts_delta(new: int, old: int) -> int:
    """Signed difference of two 16-bit encoder readings, modulo 65536 (roll-over safe)."""
    d = (int(new) - int(old)) & 0xFFFF
    return d - 0x10000 if d >= 0x8000 else d


# -- frames and parser -------------------------------------------------------------

@dataclass(frozen=True, slots=True)
class SensorFrame:
    """One decoded stream frame."""

    bumps_wheeldrops: int
    light_bumper: int
    left_counts: int   # signed 16-bit as sent
    right_counts: int
    oi_mode: int
    raw: bytes = b""

    @property
    def bump_right(self) -> bool:
        return bool(self.bumps_wheeldrops & 0x01)

    @property
    def bump_left(self) -> bool:
        return bool(self.bumps_wheeldrops & 0x02)

    @property
    def wheel_drop(self) -> bool:
        """Either wheel dropped (bits 2, 3)."""
        return bool(self.bumps_wheeldrops & 0x0C)

    def light(self, bit: int) -> bool:
        """Light-bumper sensor ``bit`` (0 left .. 5 right) sees an obstacle."""
        return bool(self.light_bumper >> bit & 1)


@dataclass
class ParserStats:
    """What the parser has seen: bytes, good frames, and why candidates failed."""

    bytes_in: int = 0
    frames: int = 0
    skipped_bytes: int = 0
    bad_length: int = 0
    bad_ids: int = 0
    bad_checksum: int = 0
    bad_values: int = 0
    overlapped: int = 0

    def as_dict(self) -> dict[str, int]:
        return dict(self.__dict__)


class StreamParser:
    """Finds valid stream frames in a byte stream with noise and truncated frames.

    A candidate frame must start with header 19, carry the expected n-bytes,
    the expected packet ids in order, and a zero checksum; on any failure the
    parser slides forward one byte, so a valid frame that follows garbage is
    never lost. The buffer is bounded: bytes that cannot start a frame are dropped.

    An 8-bit checksum alone lets about one in 256 false candidates through, and a
    truncated frame followed by a real one is exactly such a candidate (its prefix,
    then the real frame's first bytes). Two further checks make false frames
    vanishingly rare: values must lie in their packet's range (spare bits of
    packets 7 and 45 clear, OI mode 0..3), and a candidate that overlaps a later
    valid candidate is dropped in its favour -- real frames never overlap, and the
    false one is the earlier, as it is built from a cut frame's head. Deciding that
    may hold a frame back until the bytes of the overlapping candidate arrive.
    """

    def __init__(self, packet_ids: Sequence[int] = STREAM_PACKETS) -> None:
        unknown = [p for p in packet_ids if p not in PACKET_SIZES]
        if unknown or not packet_ids:
            raise ValueError(f"unsupported stream packet ids {unknown or list(packet_ids)}")
        self.packet_ids = tuple(packet_ids)
        self.n_bytes = sum(1 + PACKET_SIZES[p] for p in self.packet_ids)
        self.frame_len = self.n_bytes + 3
        self.stats = ParserStats()
        self._buf = bytearray()

    def feed(self, data: bytes) -> list[SensorFrame]:
        """Add bytes; return the complete valid frames now available, in order."""
        self.stats.bytes_in += len(data)
        self._buf += data
        out: list[SensorFrame] = []
        buf, i, n = self._buf, 0, self.frame_len
        while True:
            j = buf.find(STREAM_HEADER, i)
            if j < 0:
                self.stats.skipped_bytes += len(buf) - i
                i = len(buf)
                break
            self.stats.skipped_bytes += j - i
            i = j
            if len(buf) - i < 2:
                break
            if buf[i + 1] != self.n_bytes:
                self.stats.bad_length += 1
                self.stats.skipped_bytes += 1
                i += 1
                continue
            if len(buf) - i < n:
                break
            frame = bytes(buf[i:i + n])
            decoded = self._decode(frame)
            if decoded is None:
                self.stats.skipped_bytes += 1
                i += 1
                continue
            later = self._overlapping_candidate(buf, i)
            if later is None:  # not decidable until more bytes arrive
                break
            if later > i:
                self.stats.overlapped += 1
                self.stats.skipped_bytes += later - i
                i = later
                continue
            out.append(decoded)
            self.stats.frames += 1
            i += n
        del buf[:i]
        return out

    def _overlapping_candidate(self, buf: bytearray, i: int) -> int | None:
        """Start of the first valid candidate overlapping the one at ``i`` (else ``i``).

        None when a header inside the candidate cannot be checked yet (its bytes
        have not all arrived).
        """
        n = self.frame_len
        j = buf.find(STREAM_HEADER, i + 1, i + n)
        while j >= 0:
            if j + 1 < len(buf) and buf[j + 1] == self.n_bytes:
                if len(buf) - j < n:
                    return None
                if self._decode(bytes(buf[j:j + n]), count=False) is not None:
                    return j
            elif j + 1 >= len(buf):
                return None
            j = buf.find(STREAM_HEADER, j + 1, i + n)
        return i

    def _decode(self, frame: bytes, *, count: bool = True) -> SensorFrame | None:
        values: dict[int, int] = {}
        k = 2
        for pid in self.packet_ids:
            if frame[k] != pid:
                self.stats.bad_ids += count
                return None
            size = PACKET_SIZES[pid]
            chunk = frame[k + 1:k + 1 + size]
            values[pid] = int.from_bytes(chunk, "big", signed=pid in (43, 44))
            if values[pid] > VALUE_MAX.get(pid, 0xFFFF):
                self.stats.bad_values += count
                return None
            k += 1 + size
        if sum(frame) & 0xFF:
            self.stats.bad_checksum += count
            return None
        return SensorFrame(values.get(7, 0), values.get(45, 0), values.get(43, 0),
                           values.get(44, 0), values.get(35, 0), frame)
