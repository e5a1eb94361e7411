"""A thin, thread-safe layer over the unmodified ``dynamixel_sdk`` (Protocol 2.0).

What this layer adds to the SDK, and why:

- ``typing.Protocol`` classes naming exactly the SDK methods headsync uses, so a change in the
  SDK shows up here and nowhere else;
- the SDK's ``(value, comm_result, error)`` triples turned into exceptions:
  :class:`CommunicationError` (no, late or corrupt status packet: retried up to
  ``max_retries`` times) and :class:`ServoError` (the servo answered with an error byte:
  never retried, the same packet would fail again);
- one lock around the port: the bus is half duplex, so a goal write must never start while a
  servo is still answering a read issued by another thread;
- replies waited for asleep: the SDK's ``*TxRx`` functions spin a core until the status
  packet arrives, which on a loaded machine starves the very thread (or, on a virtual bus,
  the emulator) that is to answer, worst of all from the runtime's SCHED_FIFO thread at
  shutdown. Every acknowledged instruction and sync read here is sent with the SDK's
  ``txPacket``, the thread sleeps in ``select`` until the bytes are buffered, and the SDK's
  ``rxPacket`` parses them;
- status packets checked to be the answer: the SDK takes any status packet of the right ID
  (and slices its data to the asked length, CRC bytes included when it is shorter), so a
  reply that came after its timeout was read as the answer to the next instruction. Here
  the ID, instruction 0x55, CRC and the data length must match what was asked;
- EEPROM writes refused while torque is on (the servo would answer with an Access Error), and
  a :meth:`DynamixelBus.torque_disabled` context manager for doing them properly;
- the USB adapter's latency timer checked on open (FTDI/U2D2 default 16 ms; docs/design.md).
"""

from __future__ import annotations

import contextlib
import logging
import os
import select
import termios
import threading
import time
from collections.abc import Iterable, Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Protocol

from headsync.core.errors import RuntimeFailure
from headsync.firmware_bridge.port_lock import PortInUse, lock_port
from headsync.firmware_bridge.protocol import (
    ALERT_BIT,
    BROADCAST_ID,
    STATUS_OVERHEAD,
    SYNC_READ_OVERHEAD,
    ErrorCode,
    Instruction,
)
from headsync.firmware_bridge.tables import Reg, Register, register

log = logging.getLogger(__name__)

# Status error byte (Protocol 2.0 status packet): bit 7 is the hardware alert (ALERT_BIT),
# bits 0-6 the error number (docs/design.md, "Hardware facts"). The alert is not a failure of
# the instruction.
# Keyed by int: the error number comes off the wire and may be one no ErrorCode names.
ERROR_NAMES: dict[int, str] = {
    ErrorCode.RESULT_FAIL: "result fail", ErrorCode.INSTRUCTION: "instruction error",
    ErrorCode.CRC: "CRC error", ErrorCode.DATA_RANGE: "data range error",
    ErrorCode.DATA_LENGTH: "data length error",
    ErrorCode.DATA_LIMIT: "data limit error", ErrorCode.ACCESS: "access error"}
SYSFS_USB_SERIAL = Path("/sys/bus/usb-serial/devices")
# What a vanished port raises: pyserial's SerialException is an OSError, but its input flush
# (the SDK's clearPort) lets termios.error through, which is not.
PORT_ERRORS = (OSError, termios.error)
# Slack on top of wire time and adapter latency before a status packet counts as missing:
# covers the servo's processing and, on a virtual bus, the emulator thread being scheduled.
# The default of DynamixelBus(reply_margin_ms=...); a profile's `reply_margin_ms` overrides it.
REPLY_MARGIN_MS = 8.0


class PortHandlerLike(Protocol):
    """The parts of ``dynamixel_sdk.PortHandler`` used here."""

    is_open: bool
    is_using: bool
    ser: Any

    def openPort(self) -> bool:  # noqa: N802 - SDK names
        """Open the serial port; True on success."""
        ...

    def closePort(self) -> None:  # noqa: N802
        """Close the serial port."""
        ...

    def setBaudRate(self, baudrate: int) -> bool:  # noqa: N802
        """Set the UART bit rate; True when the adapter accepts it."""
        ...

    def getBaudRate(self) -> int:  # noqa: N802
        """The bit rate the port is set to."""
        ...

    def getBytesAvailable(self) -> int:  # noqa: N802
        """Bytes waiting in the receive buffer."""
        ...

    def setPacketTimeoutMillis(self, msec: float) -> None:  # noqa: N802
        """Start a reply timeout of ``msec`` ms for the next status packet."""
        ...


class PacketHandlerLike(Protocol):
    """The parts of ``dynamixel_sdk.Protocol2PacketHandler`` used here."""

    def txPacket(self, port: PortHandlerLike, txpacket: list[int]) -> int:  # noqa: N802
        """Send ``txpacket`` (the SDK fills in length and CRC); returns a COMM_* result."""
        ...

    def rxPacket(self, port: PortHandlerLike,  # noqa: N802
                 fast_option: bool) -> tuple[list[int], int]:
        """Read one status packet; returns its bytes and a COMM_* result."""
        ...

    def broadcastPing(self, port: PortHandlerLike) -> tuple[dict, int]:  # noqa: N802
        """Ping every ID; returns the answers by ID and a COMM_* result."""
        ...

    def writeTxOnly(self, port: PortHandlerLike, dxl_id: int, address: int,  # noqa: N802
                    length: int, data: list[int]) -> int:
        """Send a WRITE of ``data`` at ``address`` without waiting for the status."""
        ...

    def syncReadTx(self, port: PortHandlerLike, start_address: int,  # noqa: N802
                   data_length: int, param: list[int], param_length: int,
                   fast_option: bool) -> int:
        """Send a SYNC READ of ``data_length`` bytes at ``start_address`` for ``param`` IDs."""
        ...

    def getTxRxResult(self, result: int) -> str:  # noqa: N802
        """Readable text of a COMM_* result code."""
        ...


class GroupSyncWriteLike(Protocol):
    """The parts of ``dynamixel_sdk.GroupSyncWrite`` used here."""

    def addParam(self, dxl_id: int, data: list[int]) -> bool:  # noqa: N802
        """Add the data for ``dxl_id``; False if that ID is already in."""
        ...

    def changeParam(self, dxl_id: int, data: list[int]) -> bool:  # noqa: N802
        """Replace the data for ``dxl_id``; False if that ID is not in."""
        ...

    def txPacket(self) -> int:  # noqa: N802
        """Send the sync write with the current data; returns a COMM_* result."""
        ...


class BusError(RuntimeFailure):
    """Base of the bus errors (CLI exit 1)."""


class CommunicationError(BusError):
    """No valid status packet (timeout, corrupt, port busy or closed) after the retries."""

    def __init__(self, message: str, dxl_id: int | None = None, comm_result: int = 0) -> None:
        super().__init__(message)
        self.dxl_id = dxl_id
        self.comm_result = comm_result


class ServoError(BusError):
    """The servo answered, with an error number in its status packet."""

    def __init__(self, message: str, dxl_id: int, error: int) -> None:
        super().__init__(message)
        self.dxl_id = dxl_id
        self.error = error


class EepromLockedError(BusError):
    """An EEPROM write was asked for while torque is on; nothing was sent."""


@dataclass
class HostBusStats:
    """The host's counters of the wire: what went out, what came back, what was missing.

    The host's view of one :class:`DynamixelBus`; the emulated servos' side of a virtual bus
    counts its own packets in :class:`headsync.firmware_bridge.virtual_bus.EmulatedBusStats`.
    """

    sync_writes: int = 0
    sync_reads: int = 0
    timeouts: int = 0
    corrupt: int = 0
    retries: int = 0
    alerts: int = 0
    stale: int = 0       # valid status packets that were not the answer asked for (discarded)

    @property
    def missing(self) -> int:
        """Status packets that never arrived intact (timeouts plus corrupt)."""
        return self.timeouts + self.corrupt


def latency_timer_ms(port_path: str, sysfs: Path = SYSFS_USB_SERIAL) -> int | None:
    """The USB-serial adapter's latency timer for ``port_path`` (symlinks followed).

    Returns None when the port is not a USB-serial device (a pty, ttyACM, or not Linux).
    """
    name = os.path.basename(os.path.realpath(port_path))
    try:
        return int((sysfs / name / "latency_timer").read_text().strip())
    except (OSError, ValueError):
        return None


def latency_advice(port_path: str, value: int) -> str:
    """The warning text for a latency timer above 1 ms: the command and the udev rule."""
    name = os.path.basename(os.path.realpath(port_path))
    return (f"{port_path}: USB latency timer is {value} ms, so every read waits up to "
            f"{2 * value} ms; set it to 1 ms now with\n"
            f"  echo 1 | sudo tee /sys/bus/usb-serial/devices/{name}/latency_timer\n"
            "and permanently with the udev rule (then replug the adapter):\n"
            "  echo 'ACTION==\"add\", SUBSYSTEM==\"usb-serial\", DRIVER==\"ftdi_sio\", "
            "ATTR{latency_timer}=\"1\"' | sudo tee /etc/udev/rules.d/99-headsync.rules\n"
            "  sudo udevadm control --reload-rules")


class DynamixelBus:
    """One serial port with Dynamixel X servos on it.

    Args:
        port_path: Serial device (``/dev/ttyUSB0``, a udev symlink, or a pseudo-terminal).
        baud: Bit rate; must be one the SDK can set.
        max_retries: Extra attempts after a missing or corrupt status packet.
        sdk: The ``dynamixel_sdk`` module (a parameter only so that it is imported lazily).
        sysfs: Where Linux lists USB-serial adapters (their ``latency_timer``).
        reply_margin_ms: Slack on top of wire time and adapter latency before a status packet
            counts as missing.
    """

    def __init__(self, port_path: str, baud: int, max_retries: int = 3, sdk: Any = None,
                 sysfs: Path = SYSFS_USB_SERIAL, reply_margin_ms: float = REPLY_MARGIN_MS
                 ) -> None:
        if sdk is None:
            import dynamixel_sdk

            sdk = dynamixel_sdk
        self._sdk = sdk
        self.port_path = port_path
        self.baud = baud
        self.max_retries = max_retries
        self.reply_margin_ms = float(reply_margin_ms)
        self.stats = HostBusStats()
        self.lock = threading.RLock()
        self.latency_ms = 0
        self.sysfs = Path(sysfs)
        self._port: PortHandlerLike | None = None
        self._ph: PacketHandlerLike = sdk.PacketHandler(2.0)
        self._torque: dict[int, bool] = {}
        self._reg_torque = register("XL430-W250", Reg.TORQUE_ENABLE)  # same on all X models

    # --- port -----------------------------------------------------------------------------

    def open(self) -> None:
        """Open the port at ``baud``, take it exclusively and check the adapter's latency timer.

        Raises:
            CommunicationError: The port cannot be opened or the baud rate set, or another
                controller holds it (the message names its PID).
        """
        if not os.path.exists(self.port_path):
            raise CommunicationError(
                f"serial port {self.port_path} does not exist; is the adapter plugged in? "
                "(ls /dev/ttyUSB* /dev/serial/by-id/)")
        port = self._sdk.PortHandler(self.port_path)
        try:
            ok = port.openPort() and port.setBaudRate(self.baud)
        except OSError as exc:  # serial.SerialException is an OSError
            raise CommunicationError(f"cannot open {self.port_path}: {exc}") from exc
        if not ok:
            raise CommunicationError(f"cannot set {self.port_path} to {self.baud} baud")
        serial_port = getattr(port, "ser", None)
        if serial_port is not None:
            try:
                lock_port(serial_port.fileno(), self.port_path)
            except PortInUse as exc:
                with contextlib.suppress(*PORT_ERRORS):
                    port.closePort()
                raise CommunicationError(str(exc)) from None
        self._port = port
        latency = latency_timer_ms(self.port_path, self.sysfs)
        if latency is not None:
            self.latency_ms = latency
            if latency > 1:
                log.warning(latency_advice(self.port_path, latency))

    def close(self) -> None:
        """Close the port (idempotent)."""
        with self.lock:
            if self._port is not None and self._port.is_open:
                with contextlib.suppress(*PORT_ERRORS):
                    self._port.closePort()
            self._port = None

    @property
    def is_open(self) -> bool:
        """Whether the port is open."""
        return self._port is not None and self._port.is_open

    @property
    def port(self) -> PortHandlerLike:
        """The open SDK port handler.

        Raises:
            CommunicationError: the port is not open.
        """
        if self._port is None:
            raise CommunicationError(f"{self.port_path} is not open")
        return self._port

    def reply_timeout_ms(self, n_bytes: int) -> float:
        """How long to wait for ``n_bytes`` of instruction and status before giving up."""
        wire_ms = n_bytes * 10.0 * 1000.0 / self.baud
        return wire_ms + 2.0 * self.latency_ms + self.reply_margin_ms

    # --- acknowledged single-servo instructions ------------------------------------------

    def _check(self, what: str, dxl_id: int, result: int, error: int) -> None:
        if result != self._sdk.COMM_SUCCESS:
            if result == self._sdk.COMM_RX_CORRUPT:
                self.stats.corrupt += 1
            else:
                self.stats.timeouts += 1
            raise CommunicationError(
                f"servo {dxl_id}: {what}: {self._ph.getTxRxResult(result)}", dxl_id, result)
        if error & ALERT_BIT:
            self.stats.alerts += 1
        number = error & ~ALERT_BIT
        if number:
            raise ServoError(f"servo {dxl_id}: {what}: "
                             f"{ERROR_NAMES.get(number, f'error {number}')}", dxl_id, error)

    def _retry(self, what: str, dxl_id: int, call) -> Any:
        last: CommunicationError | None = None
        for attempt in range(self.max_retries + 1):
            if attempt:
                self.stats.retries += 1
            with self.lock:
                try:
                    self._drop_stale_input()
                    return call()
                except CommunicationError as exc:
                    log.debug("%s (attempt %d)", exc, attempt + 1)
                    last = exc
                except PORT_ERRORS as exc:  # the port went away under us
                    raise CommunicationError(f"servo {dxl_id}: {what}: port error: {exc}",
                                             dxl_id) from exc
        assert last is not None
        raise CommunicationError(f"{last} (after {self.max_retries} retries)", dxl_id,
                                 last.comm_result)

    def _drop_stale_input(self) -> None:
        """Discard bytes already waiting: a status packet that came after its timeout would
        otherwise be taken for the answer to the next instruction (same ID, wrong data). The
        SDK's ``clearPort`` only drains output."""
        port = self.port
        if port.getBytesAvailable():
            port.ser.reset_input_buffer()

    # --- one instruction, one status packet ---------------------------------------------

    def _transact(self, dxl_id: int, instruction: int, params: list[int], n_reply: int
                  ) -> tuple[bytes, int, int]:
        """Send one instruction to ``dxl_id`` and wait, asleep, for its status packet.

        The SDK's ``txRxPacket`` spins a core until the reply comes and takes any status
        packet of the right ID as the answer, whatever its length. Here the SDK's own
        ``txPacket`` sends (header, stuffing, CRC) and ``rxPacket`` parses (header, 0x55, CRC),
        but the thread sleeps in ``select`` until the bytes are there, and a status packet that
        is not the answer (another ID, or a data length other than asked: a reply that came
        after its timeout) is discarded and counted in ``stats.stale``.

        Returns:
            ``(data, comm_result, error)`` as the SDK's ``*TxRx`` functions do.
        """
        sdk = self._sdk
        port = self.port
        length = len(params) + 3            # instruction + params + CRC
        tx = [0] * (length + 7)
        tx[4], tx[5], tx[6], tx[7] = dxl_id, length & 0xFF, length >> 8, instruction
        tx[8:8 + len(params)] = params
        result = self._ph.txPacket(port, tx)
        port.is_using = False
        if result != sdk.COMM_SUCCESS:
            return b"", result, 0
        timeout_ms = self.reply_timeout_ms(len(tx) + STATUS_OVERHEAD + n_reply)
        deadline = time.monotonic() + timeout_ms / 1000.0
        answers, result, n_corrupt = self._receive({dxl_id: n_reply}, deadline)
        if dxl_id in answers:
            error, data = answers[dxl_id]
            return data, sdk.COMM_SUCCESS, error
        return b"", sdk.COMM_RX_CORRUPT if n_corrupt else result, 0

    def _receive(self, wanted: dict[int, int], deadline: float
                 ) -> tuple[dict[int, tuple[int, bytes]], int, int]:
        """Status packets for ``wanted`` (id -> data length) until all came or ``deadline``.

        Returns:
            ``({id: (error byte, data)}, comm_result of the last failure, corrupt packets
            seen)``. A servo that answers with an error number carries no data; that is
            accepted too.
        """
        sdk = self._sdk
        port = self.port
        pending = dict(wanted)
        got: dict[int, tuple[int, bytes]] = {}
        last = sdk.COMM_RX_TIMEOUT
        n_corrupt = 0
        while pending:
            shortest = STATUS_OVERHEAD + min(pending.values())
            if not self._await_bytes(port, shortest, deadline):
                last = sdk.COMM_RX_CORRUPT if port.getBytesAvailable() else sdk.COMM_RX_TIMEOUT
                break
            # The bytes are buffered: rxPacket only waits (spins) for a packet whose byte
            # stuffing made it longer than expected, and at most until our deadline.
            port.setPacketTimeoutMillis(max(0.0, (deadline - time.monotonic()) * 1000.0))
            rx, result = self._ph.rxPacket(port, False)
            if result != sdk.COMM_SUCCESS:
                n_corrupt += result == sdk.COMM_RX_CORRUPT
                last = result
                if len(wanted) == 1:
                    break  # most likely the one answer, broken: retry now, not at the deadline
                continue
            dxl_id, error = rx[4], rx[8]
            n_data = (rx[5] | rx[6] << 8) - 4    # length counts instruction, error and CRC
            want = pending.get(dxl_id)
            if rx[7] != Instruction.STATUS or want is None or \
                    not (n_data == want or (error & ~ALERT_BIT and n_data == 0)):
                self.stats.stale += 1
                log.debug("discarded a status packet of ID %d with %d data bytes (waiting "
                          "for %s)", dxl_id, n_data, pending)
                continue
            got[dxl_id] = (error, bytes(rx[9:9 + n_data]))
            del pending[dxl_id]
        return got, last, n_corrupt

    def _await_bytes(self, port: PortHandlerLike, n: int, deadline: float) -> bool:
        """Sleep until ``n`` bytes are buffered on ``port`` (True) or ``deadline`` (False).

        ``select`` wakes as soon as bytes arrive; while fewer than ``n`` are buffered it
        would return at once, so the thread then sleeps the wire time of the missing bytes.
        """
        fd = port.ser.fileno()
        while True:
            have = port.getBytesAvailable()
            if have >= n:
                return True
            left = deadline - time.monotonic()
            if left <= 0:
                return False
            if have:
                time.sleep(min(left, max((n - have) * 10.0 / self.baud, 1e-4)))
            else:
                select.select([fd], [], [], left)

    def ping(self, dxl_id: int, retries: bool = True) -> int:
        """The model number of servo ``dxl_id``.

        Raises:
            CommunicationError: No answer (after the retries, if ``retries``).
        """
        def call() -> int:
            params, result, error = self._transact(dxl_id, Instruction.PING, [], 3)
            self._check("ping", dxl_id, result, error)
            return params[0] | params[1] << 8

        if not retries:
            with self.lock:
                try:
                    self._drop_stale_input()
                    return call()
                except PORT_ERRORS as exc:
                    raise CommunicationError(f"servo {dxl_id}: ping: port error: {exc}",
                                             dxl_id) from exc
        return self._retry("ping", dxl_id, call)

    def broadcast_ping(self) -> dict[int, tuple[int, int]]:
        """Every servo on the bus: ``{id: (model_number, firmware_version)}``."""
        with self.lock:
            found, result = self._ph.broadcastPing(self.port)
        if result != self._sdk.COMM_SUCCESS and not found:
            return {}
        return {int(i): (int(v[0]), int(v[1])) for i, v in found.items()}

    def read(self, dxl_id: int, reg: Register) -> int:
        """Read one register (acknowledged, retried)."""
        def call() -> int:
            params = [reg.address & 0xFF, reg.address >> 8, reg.size & 0xFF, reg.size >> 8]
            data, result, error = self._transact(dxl_id, Instruction.READ, params, reg.size)
            self._check(f"read {reg.name}", dxl_id, result, error)
            return reg.decode(data)

        return self._retry(f"read {reg.name}", dxl_id, call)

    def write(self, dxl_id: int, reg: Register, value: int) -> None:
        """Write one register and wait for the acknowledgement (retried).

        Raises:
            EepromLockedError: ``reg`` is in EEPROM and torque is on; nothing is sent.
            ServoError: The servo refused the value (range, access).
            CommunicationError: No acknowledgement after the retries.
        """
        if reg.eeprom and self.torque_on(dxl_id):
            raise EepromLockedError(
                f"servo {dxl_id}: refusing to write EEPROM register {reg.name} with torque "
                "on (use torque_disabled())")
        data = list(reg.encode(value))

        def call() -> None:
            params = [reg.address & 0xFF, reg.address >> 8, *data]
            _, result, error = self._transact(dxl_id, Instruction.WRITE, params, 0)
            self._check(f"write {reg.name} = {value}", dxl_id, result, error)

        self._retry(f"write {reg.name}", dxl_id, call)
        if reg.address == self._reg_torque.address:
            self._torque[dxl_id] = bool(value)

    def broadcast_write(self, reg: Register, value: int) -> None:
        """Write one RAM register on every servo at once (no acknowledgement)."""
        if reg.eeprom:
            raise EepromLockedError(f"refusing a broadcast write of EEPROM register {reg.name}")
        with self.lock:
            try:
                self._ph.writeTxOnly(self.port, BROADCAST_ID, reg.address, reg.size,
                                     list(reg.encode(value)))
            except PORT_ERRORS as exc:
                raise CommunicationError(f"broadcast write {reg.name}: port error: {exc}") from exc
        if reg.address == self._reg_torque.address:
            for dxl_id in self._torque:
                self._torque[dxl_id] = bool(value)

    def write_unacknowledged(self, dxl_id: int, reg: Register, value: int) -> None:
        """Write one RAM register to one servo without waiting for a status packet (for
        Status Return Level itself: a servo at level 0 or 1 does not answer writes)."""
        if reg.eeprom:
            raise EepromLockedError(f"refusing an unacknowledged write of EEPROM register "
                                    f"{reg.name}")
        with self.lock:
            try:
                self._ph.writeTxOnly(self.port, dxl_id, reg.address, reg.size,
                                     list(reg.encode(value)))
                # A servo already at level 2 does answer: let that status packet arrive and
                # drop it, or the next read would parse it as its own reply.
                port = self.port
                deadline = time.monotonic() + self.reply_timeout_ms(
                    2 * STATUS_OVERHEAD + reg.size) / 1000.0
                self._await_bytes(port, STATUS_OVERHEAD, deadline)
                port.ser.reset_input_buffer()
            except PORT_ERRORS as exc:
                raise CommunicationError(f"servo {dxl_id}: write {reg.name}: port error: "
                                         f"{exc}", dxl_id) from exc

    def reboot(self, dxl_id: int) -> None:
        """Send the Reboot instruction (clears a hardware error; torque comes back off)."""
        def call() -> None:
            _, result, error = self._transact(dxl_id, Instruction.REBOOT, [], 0)
            self._check("reboot", dxl_id, result, error)

        self._retry("reboot", dxl_id, call)
        self._torque[dxl_id] = False

    # --- torque bookkeeping ---------------------------------------------------------------

    def torque_on(self, dxl_id: int) -> bool:
        """Whether torque is on (read from the servo the first time, then tracked)."""
        if dxl_id not in self._torque:
            self._torque[dxl_id] = bool(self.read(dxl_id, self._reg_torque))
        return self._torque[dxl_id]

    def forget_torque(self, dxl_id: int) -> None:
        """Drop the tracked torque state (the servo was rebooted or may have changed it)."""
        self._torque.pop(dxl_id, None)

    @contextlib.contextmanager
    def torque_disabled(self, ids: Iterable[int], restore: bool = True) -> Iterator[None]:
        """Torque off on ``ids`` for the block (EEPROM writes), then back as it was.

        Args:
            ids: The servos.
            restore: Turn torque back on afterwards for those that had it on.
        """
        ids = list(ids)
        was_on = {i: self.torque_on(i) for i in ids}
        for i in ids:
            if was_on[i]:
                self.write(i, self._reg_torque, 0)
        try:
            yield
        finally:
            if restore:
                for i in ids:
                    if was_on[i]:
                        self.write(i, self._reg_torque, 1)

    # --- group instructions ---------------------------------------------------------------

    def make_sync_write(self, reg: Register, ids: Sequence[int]) -> SyncWriter:
        """A reusable GroupSyncWrite of ``reg`` to ``ids`` (no status packets)."""
        return SyncWriter(self, reg, ids)

    def sync_read(self, start: int, length: int, ids: Sequence[int]
                  ) -> tuple[dict[int, bytes], dict[int, int]]:
        """One Sync Read of ``length`` bytes from ``start`` on ``ids``, retried for the missing.

        The SDK would spin on the CPU until the status packets come; here the request is sent,
        the thread sleeps in ``select`` until status packets are buffered, the SDK parses each,
        and each is checked to be the answer (an asked ID, not yet answered, with ``length``
        data bytes); anything else is discarded (``stats.stale``), see :meth:`_receive`.

        Returns:
            ``(data, errors)``: the bytes of each servo that answered, and the status error
            byte of each (the hardware alert is bit 7). Servos missing after the retries are
            absent from both.
        """
        data: dict[int, bytes] = {}
        errors: dict[int, int] = {}
        wanted = list(ids)
        for attempt in range(self.max_retries + 1):
            if attempt:
                self.stats.retries += 1
            got, errs = self._sync_read_once(start, length, wanted)
            data.update(got)
            errors.update(errs)
            wanted = [i for i in wanted if i not in got]
            if not wanted:
                break
        return data, errors

    def _sync_read_once(self, start: int, length: int, ids: list[int]
                        ) -> tuple[dict[int, bytes], dict[int, int]]:
        sdk = self._sdk
        expect = (STATUS_OVERHEAD + length) * len(ids)
        timeout_ms = self.reply_timeout_ms(expect + SYNC_READ_OVERHEAD + len(ids))
        got: dict[int, bytes] = {}
        errs: dict[int, int] = {}
        with self.lock:
            port = self.port
            self.stats.sync_reads += 1
            try:
                self._drop_stale_input()
                result = self._ph.syncReadTx(port, start, length, list(ids), len(ids), False)
                port.is_using = False
                if result != sdk.COMM_SUCCESS:
                    self.stats.timeouts += len(ids)
                    return got, errs
                deadline = time.monotonic() + timeout_ms / 1000.0
                answers, _, n_corrupt = self._receive({i: length for i in ids}, deadline)
            except PORT_ERRORS as exc:
                raise CommunicationError(f"{self.port_path}: port error during sync read: "
                                         f"{exc}") from exc
        for dxl_id, (error, raw) in answers.items():
            if error & ~ALERT_BIT:
                continue  # the servo refused the read (no data); counted as missing
            got[dxl_id] = raw
            errs[dxl_id] = error
            if error & ALERT_BIT:
                self.stats.alerts += 1
        missing = len(ids) - len(got)
        if missing:
            log.debug("sync read of %d bytes at %d: no answer from %s within %.1f ms "
                      "(%d corrupt)", length, start, [i for i in ids if i not in got],
                      timeout_ms, n_corrupt)
        self.stats.corrupt += min(n_corrupt, missing)
        self.stats.timeouts += max(0, missing - n_corrupt)
        return got, errs


class SyncWriter:
    """A GroupSyncWrite kept across ticks: only the parameters change."""

    def __init__(self, bus: DynamixelBus, reg: Register, ids: Sequence[int]) -> None:
        self._bus = bus
        self._reg = reg
        self._ids = list(ids)
        self._group: GroupSyncWriteLike = bus._sdk.GroupSyncWrite(
            bus.port, bus._ph, reg.address, reg.size)
        for i in self._ids:
            self._group.addParam(i, list(reg.encode(0)))

    def send(self, values: Sequence[int]) -> None:
        """Send one value per id in one packet.

        Raises:
            CommunicationError: The packet could not be written to the port.
        """
        for dxl_id, value in zip(self._ids, values, strict=True):
            self._group.changeParam(dxl_id, list(self._reg.encode(value)))
        with self._bus.lock:
            try:
                result = self._group.txPacket()
            except PORT_ERRORS as exc:
                raise CommunicationError(f"{self._bus.port_path}: port error: {exc}") from exc
        if result != self._bus._sdk.COMM_SUCCESS:
            raise CommunicationError(f"sync write {self._reg.name}: "
                                     f"{self._bus._ph.getTxRxResult(result)}")
        self._bus.stats.sync_writes += 1
