"""The profile's joints as the bus sees them: servo ID, model, direction and zero offset.

Shared by the parts of the Dynamixel driver (start-up, write path, monitor), which all convert
between joint angles and servo ticks the same way.

Angles: a joint angle ``q`` (radians, profile frame) and the servo's reported angle ``r``
(radians from tick 2048, after the Drive Mode reversal) relate by ``r = q + d * z`` with
direction ``d`` and zero offset ``z``: the shaft sits at ``z + d * q`` and reverse mode
reports ``r = d * shaft`` (see :mod:`headsync.firmware_bridge.physics`).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

from headsync.core.errors import InputError
from headsync.core.joints import JOINT_ORDER
from headsync.firmware_bridge import tables
from headsync.firmware_bridge.tables import Reg


@dataclass(frozen=True)
class Joint:
    """One joint of the profile with what the driver derives from it."""

    name: str
    index: int
    dxl_id: int
    model: str
    direction: int
    zero_offset_rad: float
    min_rad: float
    max_rad: float

    def to_reported(self, q: float) -> float:
        """Joint angle -> the servo's reported angle (after its Drive Mode reversal)."""
        return q + self.direction * self.zero_offset_rad

    def from_reported(self, r: float) -> float:
        """The servo's reported angle -> joint angle."""
        return r - self.direction * self.zero_offset_rad

    def ticks(self, q: float) -> int:
        """Joint angle -> the servo's position ticks."""
        return tables.rad_to_ticks(self.to_reported(q))

    def angle(self, ticks: int) -> float:
        """The servo's position ticks -> joint angle."""
        return self.from_reported(tables.ticks_to_rad(ticks))

    def reg(self, name: str) -> tables.Register:
        """Register ``name`` in this joint's servo model."""
        return tables.register(self.model, name)

    @property
    def label(self) -> str:
        """The joint as messages name it: ``"pan (ID 1)"``."""
        return f"{self.name} (ID {self.dxl_id})"


def joints_of(profile) -> list[Joint]:
    """The profile's joints in (pan, tilt, roll) order, their tick limits checked.

    Raises:
        InputError: A limit falls outside the servo's 0..4095 position range.
    """
    out = []
    for i, name in enumerate(JOINT_ORDER):
        jp = profile.joint(name)
        j = Joint(name, i, jp.id, jp.model, jp.direction, jp.zero_offset_rad, jp.min_rad,
                  jp.max_rad)
        for what, q in (("min_rad", j.min_rad), ("max_rad", j.max_rad)):
            t = j.ticks(q)
            if not 0 <= t < tables.TICKS_PER_TURN:
                raise InputError(f"profile {profile.name}: joints.{name}.{what} = {q} with "
                                 f"zero_offset_rad {j.zero_offset_rad} is servo tick {t}, "
                                 f"outside 0..{tables.TICKS_PER_TURN - 1}")
        out.append(j)
    return out


def state_block(models: Sequence[str]) -> tuple[int, int]:
    """Start address and length of the state Sync Read (the same on all models).

    Raises:
        ValueError: The models place those registers differently (no common Sync Read).
    """
    layouts = set()
    for model in models:
        regs = [tables.load_register(model), tables.register(model, Reg.PRESENT_VELOCITY),
                tables.register(model, Reg.PRESENT_POSITION),
                tables.register(model, Reg.PRESENT_INPUT_VOLTAGE),
                tables.register(model, Reg.PRESENT_TEMPERATURE)]
        start = min(r.address for r in regs)
        end = max(r.address + r.size for r in regs)
        layouts.add((start, end - start))
    if len(layouts) != 1:
        raise ValueError(f"servo models {sorted(set(models))} have different state layouts")
    return layouts.pop()
