"""The safe-state sequence of a Dynamixel head, retried until every servo confirms it.

A shutdown that is sent once may fall into an outage (a loose cable, a burst of noise, an
adapter replugged) and leave the head under torque with nothing said. So
:func:`bring_to_safe_state` repeats, in rounds, until each servo *reads back* the safe state
or ``deadline_s`` passes:

1. torque off by broadcast (policy ``"torque_off"``): unacknowledged, so it works even when
   status packets are lost;
2. Bus Watchdog 0 by broadcast: it clears a watchdog trip and disarms the watchdog, so a
   holding servo keeps holding after the host has gone (and the next start finds it clean);
3. one Sync Read of Torque Enable(64) .. Bus Watchdog(98) from the servos not yet confirmed.

A servo is confirmed when Torque Enable reads 0 and Bus Watchdog 0 (``"torque_off"``), or Bus
Watchdog 0 (``"hold"``: it then holds its goal, or is limp if a hardware error switched it
off). Broadcasts plus a read-back cost three packets a round for the whole head, whatever the
faults; the acknowledgement of a unicast write would prove no more than the read-back does.
A port that failed (an unplugged adapter) is reopened between rounds.

The :class:`ShutdownReport` names each servo's outcome, for the log, the run summary and the
exit code (``controller/runtime.py``).
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass, field

from headsync.firmware_bridge.bus import PORT_ERRORS, BusError, DynamixelBus
from headsync.firmware_bridge.head_joints import Joint
from headsync.firmware_bridge.tables import Reg, Register

log = logging.getLogger(__name__)

# Pause between rounds: long enough not to flood a bus that is coming back, short beside the
# outages worth riding out (a servo's reply timeout is about 10 ms).
ROUND_PAUSE_S = 0.02


@dataclass
class ServoOutcome:
    """What one servo read back at shutdown (None: never read)."""

    joint: str
    label: str
    policy: str
    torque: int | None = None
    watchdog: int | None = None
    last_error: str = ""

    @property
    def confirmed(self) -> bool:
        """The policy's safe state read back: torque off and watchdog 0, or watchdog 0."""
        if self.watchdog != 0:
            return False
        return self.policy == "hold" or self.torque == 0

    @property
    def safe(self) -> bool:
        """Known not to be left driving: torque read back off, or a confirmed hold."""
        return self.torque == 0 or self.confirmed

    def describe(self) -> str:
        """One phrase for the report, e.g. ``"torque off, confirmed"``."""
        if self.confirmed:
            return "torque off, confirmed" if self.torque == 0 else "holding, confirmed"
        if self.torque == 0:
            return "torque off, confirmed; bus watchdog not cleared"
        seen = "torque reads on" if self.torque == 1 else "no answer"
        why = f"; {self.last_error}" if self.last_error else ""
        if self.policy == "hold" and self.torque == 1:
            return f"NOT confirmed: holding with the bus watchdog still armed{why}"
        return f"NOT confirmed: may still have torque ({seen}{why})"


@dataclass
class ShutdownReport:
    """The outcome of :func:`bring_to_safe_state`, per servo in joint order."""

    policy: str
    servos: list[ServoOutcome] = field(default_factory=list)
    rounds: int = 0
    elapsed_s: float = 0.0

    @property
    def safe(self) -> bool:
        """Every servo is known safe (see :attr:`ServoOutcome.safe`)."""
        return all(s.safe for s in self.servos)

    @property
    def unsafe(self) -> list[ServoOutcome]:
        """The servos not known safe."""
        return [s for s in self.servos if not s.safe]

    def as_dict(self) -> dict[str, str]:
        """``{joint: outcome}``, for the run summary (``"shutdown"``)."""
        return {s.joint: s.describe() for s in self.servos}

    def message(self) -> str:
        """One line naming the servos that may still have torque ('' when all are safe)."""
        bad = self.unsafe
        if not bad:
            return ""
        names = ", ".join(s.label for s in bad)
        return (f"head NOT brought to a safe state: servo{'s' if len(bad) > 1 else ''} "
                f"{names} may still have torque (not confirmed within {self.elapsed_s:.1f} s, "
                f"{self.rounds} attempts)")


def bring_to_safe_state(bus: DynamixelBus, joints: list[Joint], policy: str,
                        deadline_s: float) -> ShutdownReport:
    """Apply ``policy`` (``"torque_off"`` or ``"hold"``) until every servo confirms it or
    ``deadline_s`` seconds have passed; at least one round is always made.

    Never raises on a bus failure (it runs on the way out of errors); the report says what
    was confirmed. The bus's own retries are off meanwhile: the rounds are the retries, and a
    servo that does not answer must not hold up the others.
    """
    t0 = time.monotonic()
    end = t0 + deadline_s
    report = ShutdownReport(policy, [ServoOutcome(j.name, j.label, policy) for j in joints])
    pending = dict(zip((j.dxl_id for j in joints), report.servos, strict=True))
    torque_reg = joints[0].reg(Reg.TORQUE_ENABLE)
    watchdog_reg = joints[0].reg(Reg.BUS_WATCHDOG)
    saved_retries = bus.max_retries
    bus.max_retries = 0
    port_failed = not bus.is_open
    try:
        while True:
            report.rounds += 1
            if port_failed:
                port_failed = not _reopen(bus, report)
            if not port_failed:
                port_failed = _one_round(bus, pending, policy, torque_reg, watchdog_reg)
            if not pending or time.monotonic() + ROUND_PAUSE_S >= end:
                break
            time.sleep(ROUND_PAUSE_S)
    finally:
        bus.max_retries = saved_retries
    report.elapsed_s = time.monotonic() - t0
    return report


def _one_round(bus: DynamixelBus, pending: dict[int, ServoOutcome], policy: str,
               torque_reg: Register, watchdog_reg: Register) -> bool:
    """Send the safe state and read it back once; returns whether the port itself failed."""
    # One read covers both registers (Torque Enable 64 .. Bus Watchdog 98 on every X model).
    start = torque_reg.address
    length = watchdog_reg.address + watchdog_reg.size - start
    try:
        with bus.lock:
            # A write cut short by a port error leaves the SDK's busy flag set, and the SDK
            # then refuses every packet ("Port is in use!"); nothing else uses the bus now.
            bus.port.is_using = False
        if policy == "torque_off":
            bus.broadcast_write(torque_reg, 0)
        bus.broadcast_write(watchdog_reg, 0)
        data, _ = bus.sync_read(start, length, list(pending))
    except (BusError, *PORT_ERRORS) as exc:
        for s in pending.values():
            s.last_error = str(exc)
        return True
    for dxl_id, raw in data.items():
        s = pending[dxl_id]
        s.torque = torque_reg.decode(raw[torque_reg.address - start:])
        s.watchdog = watchdog_reg.decode(raw[watchdog_reg.address - start:])
        s.last_error = ""
        if s.confirmed:
            del pending[dxl_id]
    for dxl_id in pending.keys() - data.keys():
        pending[dxl_id].last_error = "no status packet"
    return False


def _reopen(bus: DynamixelBus, report: ShutdownReport) -> bool:
    """Close and reopen a port that failed (an adapter replugged under the same name)."""
    bus.close()
    try:
        bus.open()
    except (BusError, *PORT_ERRORS) as exc:
        for s in report.servos:
            if not s.confirmed:
                s.last_error = str(exc)
        return False
    log.info("shutdown: %s reopened", bus.port_path)
    return True
