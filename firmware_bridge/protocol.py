"""Dynamixel Protocol 2.0 packets: CRC, byte stuffing, building and a resynchronising parser.

Wire format (ROBOTIS e-manual, "DYNAMIXEL Protocol 2.0")::

    FF FF FD 00 | ID | LEN_L LEN_H | INST | params ... | CRC_L CRC_H

LEN counts INST + params + CRC after stuffing. The CRC is CRC-16/BUYPASS (poly 0x8005, init 0,
no reflection) over every byte before it, stuffed. Byte stuffing keeps the header out of the
body: in INST..params, every ``FF FF FD`` is followed by an inserted ``FD``. A status packet
has INST 0x55 and starts its params with the error byte.

Everything here is pure and allocation-light; the emulator and the tests build on it.
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from enum import IntEnum

HEADER = b"\xff\xff\xfd\x00"
BROADCAST_ID = 0xFE
MAX_ID = 0xFC
# The SDK refuses packets above 1 KiB (TXPACKET_MAX_LEN/RXPACKET_MAX_LEN); so do we.
MAX_LENGTH = 1024


class Instruction(IntEnum):
    """Protocol 2.0 instruction codes (the INST byte)."""
    PING = 0x01
    READ = 0x02
    WRITE = 0x03
    REG_WRITE = 0x04
    ACTION = 0x05
    FACTORY_RESET = 0x06
    REBOOT = 0x08
    CLEAR = 0x10
    CONTROL_TABLE_BACKUP = 0x20
    STATUS = 0x55
    SYNC_READ = 0x82
    SYNC_WRITE = 0x83
    FAST_SYNC_READ = 0x8A
    BULK_READ = 0x92
    BULK_WRITE = 0x93
    FAST_BULK_READ = 0x9A


class ErrorCode(IntEnum):
    """The low 7 bits of a status packet's error byte."""

    NONE = 0
    RESULT_FAIL = 1
    INSTRUCTION = 2
    CRC = 3
    DATA_RANGE = 4
    DATA_LENGTH = 5
    DATA_LIMIT = 6
    ACCESS = 7


ALERT_BIT = 0x80  # "hardware alert": read Hardware Error Status(70)

# Bytes of a packet around its payload, for sizing reply timeouts before a packet is parsed.
# A status packet: header(4) + ID + length(2) + INST + error + CRC(2), then its data.
STATUS_OVERHEAD = len(HEADER) + 1 + 2 + 1 + 1 + 2
# A sync read instruction: header(4) + ID + length(2) + INST + address(2) + data length(2)
# + CRC(2), then one byte per servo ID.
SYNC_READ_OVERHEAD = len(HEADER) + 1 + 2 + 1 + 2 + 2 + 2


def _make_crc_table() -> list[int]:
    table = []
    for i in range(256):
        crc = i << 8
        for _ in range(8):
            crc = ((crc << 1) ^ 0x8005) if crc & 0x8000 else (crc << 1)
        table.append(crc & 0xFFFF)
    return table


_CRC_TABLE = _make_crc_table()


def crc16(data: bytes | bytearray | memoryview, crc: int = 0) -> int:
    """CRC-16 (poly 0x8005, init 0, MSB first) as Protocol 2.0 uses it."""
    table = _CRC_TABLE
    for b in data:
        crc = ((crc << 8) ^ table[((crc >> 8) ^ b) & 0xFF]) & 0xFFFF
    return crc


def stuff(body: bytes | bytearray) -> bytes:
    """Insert ``FD`` after every ``FF FF FD`` in ``body`` (INST + params)."""
    if b"\xff\xff\xfd" not in body:
        return bytes(body)
    out = bytearray()
    run = 0  # how much of FF FF FD has just been seen
    for b in body:
        out.append(b)
        if run == 2 and b == 0xFD:
            out.append(0xFD)
            run = 0
        elif b == 0xFF:
            run = 2 if run >= 1 else 1
        else:
            run = 0
    return bytes(out)


def unstuff(body: bytes | bytearray) -> bytes:
    """Remove the ``FD`` that follows every ``FF FF FD`` in a stuffed ``body``."""
    if b"\xff\xff\xfd\xfd" not in body:
        return bytes(body)
    out = bytearray()
    run = 0
    skip = False
    for b in body:
        if skip:
            skip = False
            if b == 0xFD:   # the inserted byte
                run = 0
                continue
        out.append(b)
        if run == 2 and b == 0xFD:
            skip = True
            run = 0
        elif b == 0xFF:
            run = 2 if run >= 1 else 1
        else:
            run = 0
    return bytes(out)


@dataclass(frozen=True)
class Packet:
    """A decoded packet: ``params`` are unstuffed; for a status packet they start with error."""

    id: int
    instruction: int
    params: bytes = b""
    size: int = field(default=0, compare=False)  # bytes on the wire (0 = not from the wire)

    @property
    def is_status(self) -> bool:
        """Whether this is a status packet (INST 0x55)."""
        return self.instruction == Instruction.STATUS

    @property
    def error(self) -> int:
        """Status error byte (0 when not a status packet)."""
        return self.params[0] if self.is_status and self.params else 0

    @property
    def data(self) -> bytes:
        """Status data after the error byte."""
        return self.params[1:] if self.is_status else self.params

    def to_bytes(self) -> bytes:
        """Encode the packet for the wire (header, byte stuffing, CRC)."""
        return build_packet(self.id, self.instruction, self.params)


def build_packet(dxl_id: int, instruction: int, params: bytes | bytearray | Sequence[int] = b""
                 ) -> bytes:
    """Encode one packet: header, ID, length, stuffed INST+params, CRC.

    Raises:
        ValueError: ID or instruction out of a byte, or the packet exceeds MAX_LENGTH.
    """
    if not 0 <= dxl_id <= 0xFF or not 0 <= instruction <= 0xFF:
        raise ValueError(f"id {dxl_id} / instruction {instruction} must fit in a byte")
    body = stuff(bytes([instruction]) + bytes(params))
    length = len(body) + 2
    if length > MAX_LENGTH:
        raise ValueError(f"packet length {length} exceeds {MAX_LENGTH}")
    head = HEADER + bytes([dxl_id, length & 0xFF, length >> 8]) + body
    crc = crc16(head)
    return head + bytes([crc & 0xFF, crc >> 8])


def build_status(dxl_id: int, error: int = 0, data: bytes | bytearray | Sequence[int] = b""
                 ) -> bytes:
    """Encode a status packet (INST 0x55) with ``error`` and ``data``."""
    return build_packet(dxl_id, Instruction.STATUS, bytes([error]) + bytes(data))


def wire_time_s(n_bytes: int, baud: int) -> float:
    """Time ``n_bytes`` take on a UART at ``baud``: 10 bits each (start, 8 data, stop)."""
    return n_bytes * 10.0 / baud


# --- instruction builders (what the SDK sends; used by tests and tools) -------------------


def u16(v: int) -> bytes:
    """``v`` as two little-endian bytes."""
    return bytes([v & 0xFF, (v >> 8) & 0xFF])


def ping(dxl_id: int) -> bytes:
    """A PING packet for ``dxl_id``."""
    return build_packet(dxl_id, Instruction.PING)


def read(dxl_id: int, address: int, length: int) -> bytes:
    """A READ packet: ``length`` bytes at ``address`` of servo ``dxl_id``."""
    return build_packet(dxl_id, Instruction.READ, u16(address) + u16(length))


def write(dxl_id: int, address: int, data: bytes) -> bytes:
    """A WRITE packet: ``data`` at ``address`` of servo ``dxl_id``."""
    return build_packet(dxl_id, Instruction.WRITE, u16(address) + bytes(data))


def reg_write(dxl_id: int, address: int, data: bytes) -> bytes:
    """A REG WRITE packet: ``data`` at ``address``, applied on the next ACTION."""
    return build_packet(dxl_id, Instruction.REG_WRITE, u16(address) + bytes(data))


def action(dxl_id: int = BROADCAST_ID) -> bytes:
    """An ACTION packet: apply the registered writes (broadcast by default)."""
    return build_packet(dxl_id, Instruction.ACTION)


def reboot(dxl_id: int) -> bytes:
    """A REBOOT packet for ``dxl_id``."""
    return build_packet(dxl_id, Instruction.REBOOT)


def factory_reset(dxl_id: int, option: int = 0xFF) -> bytes:
    """A FACTORY RESET packet (``option`` 0xFF all, 0x01 all but ID, 0x02 all but ID and baud)."""
    return build_packet(dxl_id, Instruction.FACTORY_RESET, bytes([option]))


def sync_read(address: int, length: int, ids: Iterable[int]) -> bytes:
    """A SYNC READ packet: ``length`` bytes at ``address`` from every servo in ``ids``."""
    return build_packet(BROADCAST_ID, Instruction.SYNC_READ,
                        u16(address) + u16(length) + bytes(ids))


def sync_write(address: int, length: int, items: dict[int, bytes]) -> bytes:
    """A SYNC WRITE packet: each servo's ``length`` bytes of ``items`` at ``address``.

    Raises:
        ValueError: an item's data is not ``length`` bytes long.
    """
    params = bytearray(u16(address) + u16(length))
    for dxl_id, data in items.items():
        if len(data) != length:
            raise ValueError(f"sync write data for id {dxl_id} is {len(data)} bytes, not {length}")
        params += bytes([dxl_id]) + bytes(data)
    return build_packet(BROADCAST_ID, Instruction.SYNC_WRITE, params)


def bulk_read(items: Iterable[tuple[int, int, int]]) -> bytes:
    """``items`` = (id, address, length) triples."""
    params = bytearray()
    for dxl_id, address, length in items:
        params += bytes([dxl_id]) + u16(address) + u16(length)
    return build_packet(BROADCAST_ID, Instruction.BULK_READ, params)


def bulk_write(items: Iterable[tuple[int, int, bytes]]) -> bytes:
    """``items`` = (id, address, data) triples."""
    params = bytearray()
    for dxl_id, address, data in items:
        params += bytes([dxl_id]) + u16(address) + u16(len(data)) + bytes(data)
    return build_packet(BROADCAST_ID, Instruction.BULK_WRITE, params)


# --- parsing -------------------------------------------------------------------------------


def decode(raw: bytes | bytearray) -> Packet:
    """Decode exactly one complete packet.

    Raises:
        ValueError: bad header, length, or CRC (the message says which).
    """
    raw = bytes(raw)
    if len(raw) < 10 or raw[:4] != HEADER:
        raise ValueError("not a Protocol 2.0 packet (header FF FF FD 00, >= 10 bytes)")
    length = raw[5] | (raw[6] << 8)
    if length < 3 or len(raw) != 7 + length:
        raise ValueError(f"length field {length} does not match {len(raw)} bytes")
    crc = raw[-2] | (raw[-1] << 8)
    if crc16(raw[:-2]) != crc:
        raise ValueError(f"CRC mismatch: packet says {crc:#06x}, computed {crc16(raw[:-2]):#06x}")
    body = unstuff(raw[7:-2])
    return Packet(raw[4], body[0], body[1:], len(raw))


@dataclass
class ParserStats:
    """Counters of a :class:`StreamParser`: packets decoded, CRC errors, bytes skipped."""
    packets: int = 0
    crc_errors: int = 0
    garbage_bytes: int = 0


@dataclass
class StreamParser:
    """Incremental parser: ``feed(bytes) -> [Packet]``; skips garbage and corrupt packets.

    A candidate starts at ``FF FF FD 00`` with a plausible ID and length. A complete candidate
    with a good CRC is a packet; with a bad CRC only its first byte is dropped and scanning
    resumes, so a real packet hidden behind a false header is still found. An incomplete
    candidate is abandoned as soon as a complete valid packet starts later in the buffer, so a
    garbage header claiming a long length cannot hold up the stream. ``crc_errors`` counts
    complete candidates that failed their CRC; ``corrupt`` (per feed) lists their IDs, which is
    what a servo needs to answer with a CRC error.
    """

    max_length: int = MAX_LENGTH
    stats: ParserStats = field(default_factory=ParserStats)
    corrupt: list[tuple[int, int]] = field(default_factory=list)  # (id, instruction)
    _buf: bytearray = field(default_factory=bytearray)

    @property
    def pending(self) -> int:
        """Bytes held back waiting for the rest of a packet."""
        return len(self._buf)

    def clear(self) -> None:
        """Drop any partial packet (e.g. after an inter-byte timeout)."""
        self.stats.garbage_bytes += len(self._buf)
        self._buf.clear()

    def feed(self, data: bytes | bytearray) -> list[Packet]:
        """Add bytes; return the packets completed by them, in order."""
        self.corrupt = []
        buf = self._buf
        buf += data
        out: list[Packet] = []
        pos = 0
        while True:
            start = self._find_header(buf, pos)
            if start < 0:
                # Keep a possible partial header (up to 3 bytes) at the end.
                keep = self._partial_header_tail(buf, pos)
                self.stats.garbage_bytes += len(buf) - pos - keep
                del buf[: len(buf) - keep]
                return out
            self.stats.garbage_bytes += start - pos
            status = self._try_packet(buf, start)
            if isinstance(status, Packet):
                out.append(status)
                self.stats.packets += 1
                pos = start + 7 + (buf[start + 5] | (buf[start + 6] << 8))
            elif status == "bad":
                # Not a packet after all: skip this header byte and look again.
                pos = start + 1
                self.stats.garbage_bytes += 1
            elif status == "incomplete":
                later = self._next_complete(buf, start + 1)
                if later < 0:
                    del buf[:start]
                    return out
                self.stats.garbage_bytes += later - start
                pos = later
            else:  # "crc"
                self.stats.crc_errors += 1
                self.corrupt.append((buf[start + 4], buf[start + 7]))
                pos = start + 1
                self.stats.garbage_bytes += 1

    # Internals -----------------------------------------------------------------------------

    @staticmethod
    def _find_header(buf: bytearray, pos: int) -> int:
        return buf.find(HEADER, pos)

    @staticmethod
    def _partial_header_tail(buf: bytearray, pos: int) -> int:
        n = len(buf) - pos
        for k in (3, 2, 1):
            if n >= k and buf[len(buf) - k:] == HEADER[:k]:
                return k
        return 0

    def _try_packet(self, buf: bytearray, start: int) -> Packet | str:
        if len(buf) - start < 7:
            return "incomplete"
        dxl_id = buf[start + 4]
        length = buf[start + 5] | (buf[start + 6] << 8)
        if dxl_id == 0xFF or dxl_id == 0xFD or length < 3 or length > self.max_length:
            return "bad"
        end = start + 7 + length
        if len(buf) < end:
            return "incomplete"
        crc = buf[end - 2] | (buf[end - 1] << 8)
        if crc16(memoryview(buf)[start:end - 2]) != crc:
            return "crc"
        body = unstuff(bytes(buf[start + 7:end - 2]))
        return Packet(dxl_id, body[0], body[1:], end - start)

    def _next_complete(self, buf: bytearray, pos: int) -> int:
        """Start of the next complete, CRC-valid packet at or after ``pos``; -1 if none."""
        while True:
            start = buf.find(HEADER, pos)
            if start < 0:
                return -1
            if isinstance(self._try_packet(buf, start), Packet):
                return start
            pos = start + 1
