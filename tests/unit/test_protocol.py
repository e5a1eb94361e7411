"""Protocol 2.0 packets and the X-series control tables.

Byte-exact examples are the instruction/status examples of the ROBOTIS e-manual ("DYNAMIXEL
Protocol 2.0", one per instruction). The unmodified dynamixel_sdk serves as a second oracle
for CRC and byte stuffing, and hypothesis fuzzes the stream parser.
"""

from __future__ import annotations

import itertools
import json
import math
import re
from pathlib import Path

import dynamixel_sdk
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from headsync.firmware_bridge import protocol as p
from headsync.firmware_bridge import tables as t

FUZZ = settings(max_examples=300, derandomize=True, deadline=None,
                suppress_health_check=[HealthCheck.too_slow])


def h(text: str) -> bytes:
    return bytes.fromhex(text)


# --- byte-exact e-manual examples ----------------------------------------------------------

EMANUAL_EXAMPLES = [
    ("ping id 1", p.ping(1), "FF FF FD 00 01 03 00 01 19 4E"),
    ("broadcast ping", p.ping(0xFE), "FF FF FD 00 FE 03 00 01 31 42"),
    ("ping status: model 1030, firmware 0x26", p.build_status(1, 0, h("06 04 26")),
     "FF FF FD 00 01 07 00 55 00 06 04 26 65 5D"),
    ("read present position", p.read(1, 132, 4), "FF FF FD 00 01 07 00 02 84 00 04 00 1D 15"),
    ("read status: 166", p.build_status(1, 0, h("A6 00 00 00")),
     "FF FF FD 00 01 08 00 55 00 A6 00 00 00 8C C0"),
    ("write goal position 512", p.write(1, 116, (512).to_bytes(4, "little")),
     "FF FF FD 00 01 09 00 03 74 00 00 02 00 00 CA 89"),
    ("write status", p.build_status(1, 0), "FF FF FD 00 01 04 00 55 00 A1 0C"),
    ("reg write goal velocity 200", p.reg_write(1, 104, (200).to_bytes(4, "little")),
     "FF FF FD 00 01 09 00 04 68 00 C8 00 00 00 AE 8E"),
    ("action", p.action(1), "FF FF FD 00 01 03 00 05 02 CE"),
    ("factory reset except ID", p.factory_reset(1, 0x01), "FF FF FD 00 01 04 00 06 01 A1 E6"),
    ("reboot", p.reboot(1), "FF FF FD 00 01 03 00 08 2F 4E"),
    ("sync read present position of 1, 2", p.sync_read(132, 4, [1, 2]),
     "FF FF FD 00 FE 09 00 82 84 00 04 00 01 02 CE FA"),
    ("sync write 150 to 1, 170 to 2",
     p.sync_write(116, 4, {1: (150).to_bytes(4, "little"), 2: (170).to_bytes(4, "little")}),
     "FF FF FD 00 FE 11 00 83 74 00 04 00 01 96 00 00 00 02 AA 00 00 00 82 87"),
    ("bulk read voltage of 1, temperature of 2", p.bulk_read([(1, 144, 2), (2, 146, 1)]),
     "FF FF FD 00 FE 0D 00 92 01 90 00 02 00 02 92 00 01 00 1A 05"),
]


@pytest.mark.parametrize(("what", "built", "expected"), EMANUAL_EXAMPLES,
                         ids=[e[0] for e in EMANUAL_EXAMPLES])
def test_packets_match_the_emanual_examples(what: str, built: bytes, expected: str) -> None:
    assert built == h(expected), what
    decoded = p.decode(h(expected))
    assert decoded.to_bytes() == h(expected)


def test_decode_names_what_is_wrong() -> None:
    good = bytearray(p.ping(1))
    good[-1] ^= 0x01
    with pytest.raises(ValueError, match="CRC"):
        p.decode(good)
    with pytest.raises(ValueError, match="length"):
        p.decode(p.ping(1) + b"\x00")
    with pytest.raises(ValueError, match="header"):
        p.decode(b"\x00" * 10)


def test_stuffing_inserts_fd_after_the_header_pattern() -> None:
    # Params FF FF FD would look like a header: the sender inserts FD, length grows by one.
    pkt = p.write(1, 0x200, h("FF FF FD"))
    assert pkt[5] | pkt[6] << 8 == 1 + 2 + 3 + 1 + 2  # inst, addr, data, stuffed FD, crc
    assert h("FF FF FD FD") in pkt[7:-2]
    assert p.decode(pkt).params == h("00 02 FF FF FD")


def test_wire_time_is_ten_bits_per_byte() -> None:
    assert p.wire_time_s(10, 1_000_000) == pytest.approx(100e-6)
    assert p.wire_time_s(14, 57600) == pytest.approx(14 * 10 / 57600)


# --- the SDK as a second oracle ------------------------------------------------------------

_SDK = dynamixel_sdk.Protocol2PacketHandler()
# Bytes that make stuffing cases likely: FF FF FD sequences, FD FD, zeros.
stuffy_bytes = st.lists(st.sampled_from([0xFF, 0xFD, 0x00, 0x55, 0x01]) | st.integers(0, 255),
                        max_size=60).map(bytes)


class _FakePort:
    """Just enough of PortHandler for the SDK's txPacket/rxPacket."""

    def __init__(self, incoming: bytes = b"") -> None:
        self.is_using = False
        self.written = b""
        self._incoming = bytearray(incoming)

    def clearPort(self) -> None:  # noqa: N802 - SDK API
        pass

    def writePort(self, packet: list[int]) -> int:  # noqa: N802
        self.written = bytes(packet)
        return len(packet)

    def readPort(self, length: int) -> bytes:  # noqa: N802
        out = bytes(self._incoming[:length])
        del self._incoming[:length]
        return out

    def isPacketTimeout(self) -> bool:  # noqa: N802
        return True


def _sdk_tx(dxl_id: int, inst: int, params: bytes) -> tuple[int, bytes]:
    """What ``Protocol2PacketHandler.txPacket`` writes for this instruction packet."""
    txpacket = [0] * (len(params) + 10)
    txpacket[4] = dxl_id
    length = len(params) + 3
    txpacket[5], txpacket[6] = length & 0xFF, length >> 8
    txpacket[7] = inst
    txpacket[8:8 + len(params)] = list(params)
    port = _FakePort()
    return _SDK.txPacket(port, txpacket), port.written


def _sdk_stuffed(dxl_id: int, inst: int, params: bytes) -> bytes:
    """The packet the SDK's own ``addStuffing`` + ``updateCRC`` make (the e-manual's form)."""
    length = len(params) + 3
    packet = _SDK.addStuffing([0xFF, 0xFF, 0xFD, 0x00, dxl_id, length & 0xFF, length >> 8, inst,
                               *params, 0, 0])
    total = (packet[5] | packet[6] << 8) + 7
    crc = _SDK.updateCRC(0, packet, total - 2)
    return bytes(packet[:total - 2]) + bytes([crc & 0xFF, crc >> 8])


@FUZZ
@given(dxl_id=st.integers(0, 0xFE), inst=st.sampled_from(list(p.Instruction)),
       params=stuffy_bytes)
def test_build_packet_equals_the_sdk(dxl_id: int, inst: int, params: bytes) -> None:
    built = p.build_packet(dxl_id, inst, params)
    assert built == _sdk_stuffed(dxl_id, inst, params)
    result, written = _sdk_tx(dxl_id, inst, params)
    assert result == dynamixel_sdk.COMM_SUCCESS
    if b"\xff\xff\xfd" not in bytes([inst]) + params:
        assert built == written


def test_sdk_txpacket_drops_its_own_stuffing() -> None:
    # dynamixel-sdk 4.1.0 (Python): addStuffing builds the stuffed packet in a new list when
    # the length grows, and txPacket ignores the return value, so it sends FF FF FD unstuffed.
    # Our builder follows the e-manual (and addStuffing's result); the driver never sends
    # such params (goal positions are < 4096), so the difference cannot reach a servo.
    params = h("FF FF FD")
    _, written = _sdk_tx(1, p.Instruction.WRITE, params)
    assert h("FF FF FD FD") not in written
    assert p.build_packet(1, p.Instruction.WRITE, params) == _sdk_stuffed(1, 3, params)
    assert h("FF FF FD FD") in p.build_packet(1, p.Instruction.WRITE, params)


@FUZZ
@given(dxl_id=st.integers(0, 0xFC), error=st.integers(0, 255), data=stuffy_bytes)
def test_sdk_decodes_our_status_packets(dxl_id: int, error: int, data: bytes) -> None:
    port = _FakePort(p.build_status(dxl_id, error, data))
    rx, result = _SDK.rxPacket(port, False)
    assert result == dynamixel_sdk.COMM_SUCCESS
    assert rx[4] == dxl_id and rx[8] == error
    assert bytes(rx[9:9 + len(data)]) == data


@FUZZ
@given(stuffy_bytes)
def test_crc_equals_the_sdk(data: bytes) -> None:
    assert p.crc16(data) == _SDK.updateCRC(0, list(data), len(data))


@FUZZ
@given(stuffy_bytes)
def test_stuffing_round_trips_and_hides_the_header(body: bytes) -> None:
    stuffed = p.stuff(body)
    assert p.unstuff(stuffed) == body
    # Every FF FF FD in the stuffed body is followed by the inserted FD.
    for m in re.finditer(re.escape(h("FF FF FD")), stuffed):
        assert stuffed[m.end():m.end() + 1] == b"\xfd"


# --- stream parser fuzzing -----------------------------------------------------------------

packets = st.builds(
    lambda i, inst, params: p.Packet(i, inst, params),
    st.integers(0, p.MAX_ID) | st.just(p.BROADCAST_ID),  # 0xFD and 0xFF are not IDs
    st.sampled_from([1, 2, 3, 0x55, 0x82, 0x83]), stuffy_bytes)


def _header_fragment(draw_bytes: bytes) -> bytes:
    return draw_bytes


garbage = st.lists(
    st.one_of(
        st.binary(max_size=12),
        st.sampled_from([h("FF"), h("FF FF"), h("FF FF FD"), h("FF FF FD 00"),
                         h("FF FF FD 00 01"), h("FF FF FD 00 01 07 00"), h("FF FF FD FD")]),
        # A truncated real packet: the classic left-over after a timeout.
        # (at most all but one byte: a whole packet is not garbage).
        st.builds(lambda pk, n: pk.to_bytes()[:min(n, len(pk.to_bytes()) - 1)], packets,
                  st.integers(1, 12)),
    ), max_size=4).map(b"".join)


def _chunks(data: bytes, cuts: list[int]) -> list[bytes]:
    points = sorted({c % (len(data) + 1) for c in cuts})
    out, last = [], 0
    for c in [*points, len(data)]:
        out.append(data[last:c])
        last = c
    return out


@FUZZ
@given(items=st.lists(st.tuples(garbage, packets), min_size=1, max_size=5),
       tail=garbage, cuts=st.lists(st.integers(0, 10_000), max_size=8))
def test_parser_resynchronises_after_garbage(items: list, tail: bytes, cuts: list[int]) -> None:
    stream = b"".join(g + pk.to_bytes() for g, pk in items) + tail
    parser = p.StreamParser()
    got = []
    for chunk in _chunks(stream, cuts):
        got += parser.feed(chunk)
    # The tail may hold a half packet that a later byte could still complete; flush it.
    parser.clear()
    assert got == [pk for _, pk in items]


@FUZZ
@given(data=st.binary(max_size=400) | stuffy_bytes, cuts=st.lists(st.integers(0, 500),
                                                                   max_size=10))
def test_parser_never_crashes_and_stays_bounded(data: bytes, cuts: list[int]) -> None:
    parser = p.StreamParser()
    for chunk in _chunks(data, cuts):
        for pk in parser.feed(chunk):
            assert pk.to_bytes() in data or pk.size > 0
        assert parser.pending <= 7 + p.MAX_LENGTH
    # And whatever came before, a clean packet afterwards is found.
    assert parser.feed(p.ping(7))[-1:] == [p.Packet(7, p.Instruction.PING)]


def test_parser_reports_corrupt_packets_and_keeps_going() -> None:
    bad = bytearray(p.read(3, 132, 4))
    bad[-2] ^= 0x55
    parser = p.StreamParser()
    got = parser.feed(bytes(bad) + p.ping(4))
    assert got == [p.Packet(4, p.Instruction.PING)]
    assert parser.stats.crc_errors == 1
    assert parser.corrupt == [(3, p.Instruction.READ)]


def test_a_false_header_claiming_a_long_length_does_not_stall_the_stream() -> None:
    # FF FF FD 00 05 00 01 claims 256 more bytes; the real packet behind it must not wait.
    parser = p.StreamParser()
    assert parser.feed(h("FF FF FD 00 05 00 01") + p.ping(2)) == [p.Packet(2, 1)]


# --- control tables ------------------------------------------------------------------------

DESIGN_ADDRESSES = {  # docs/design.md, "Hardware facts": same on the three models
    "id": 7, "baud_rate": 8, "return_delay_time": 9, "drive_mode": 10, "operating_mode": 11,
    "homing_offset": 20, "velocity_limit": 44, "max_position_limit": 48,
    "min_position_limit": 52, "shutdown": 63, "torque_enable": 64, "led": 65,
    "status_return_level": 68, "hardware_error_status": 70, "position_d_gain": 80,
    "position_i_gain": 82, "position_p_gain": 84, "bus_watchdog": 98, "goal_velocity": 104,
    "profile_acceleration": 108, "profile_velocity": 112, "goal_position": 116, "moving": 122,
    "present_velocity": 128, "present_position": 132, "present_input_voltage": 144,
    "present_temperature": 146,
}


@pytest.mark.parametrize("model", list(t.MODEL_NUMBERS))
def test_control_table_is_complete_and_consistent(model: str) -> None:
    table = t.control_table(model)
    for name, address in DESIGN_ADDRESSES.items():
        assert table[name].address == address, name
    assert t.load_register(model).address == 126
    assert table[t.Reg.MODEL_NUMBER].default == t.MODEL_NUMBERS[model]
    # No two registers overlap; EEPROM is below 64; every entry cites its manual page.
    spans = sorted((r.address, r.address + r.size, r.name) for r in table.values())
    for (_, end, a), (start, _, b) in itertools.pairwise(spans):
        assert end <= start, f"{a} overlaps {b}"
    page = t.model_info(model).page
    for r in table.values():
        assert r.eeprom == (r.address < 64), r.name
        assert r.page.startswith(page + "#"), r.name
        if not r.name.startswith("indirect_"):
            assert r.name in set(t.Reg), f"{r.name} missing from Reg"
        if isinstance(r.min, int) and isinstance(r.max, int):
            assert r.min <= r.max, r.name
            if r.default is not None and r.writable:
                assert r.min <= r.default <= r.max, r.name


def test_every_reg_name_exists_on_some_model() -> None:
    names = set().union(*(t.control_table(m) for m in t.MODEL_NUMBERS))
    assert set(t.Reg) <= names


def test_model_differences_are_in_the_data() -> None:
    assert "present_load" in t.control_table("XL430-W250")
    assert "goal_current" not in t.control_table("XL430-W250")
    assert t.control_table("XM430-W350")["present_current"].unit == "2.69 mA"
    assert t.control_table("XL330-M288")["indirect_data_1"].address == 208
    assert t.control_table("XL430-W250")["indirect_data_1"].address == 224
    assert t.control_table("XL330-M288")["baud_rate"].max == 6  # no 4.5 Mbps on XL330


def test_dependent_ranges_resolve_against_other_registers() -> None:
    goal = t.control_table("XL430-W250")["goal_velocity"]
    assert goal.bounds({"velocity_limit": 265}.__getitem__) == (-265, 265)


def test_unknown_model_is_an_input_error() -> None:
    from headsync.core.errors import InputError

    with pytest.raises(InputError, match="XL999"):
        t.control_table("XL999")


def test_tables_are_plain_data_files() -> None:
    for model, name in t.MODEL_FILES.items():
        doc = json.loads((Path(t.TABLE_DIR) / name).read_text())
        assert doc["model"] == model and doc["model_number"] == t.MODEL_NUMBERS[model]


@given(st.floats(-math.pi, math.pi))
def test_angle_conversion_round_trips_within_half_a_tick(rad: float) -> None:
    assert abs(t.ticks_to_rad(t.rad_to_ticks(rad)) - rad) <= t.RAD_PER_TICK / 2 + 1e-12


def test_unit_conversions() -> None:
    assert t.rad_to_ticks(0.0) == 2048
    assert t.rad_to_ticks(math.pi / 2) == 3072
    assert abs(t.RAD_PER_TICK - 0.00153398) <= 1e-8
    assert t.velocity_units_to_rad_s(1) == pytest.approx(0.229 * 2 * math.pi / 60)
    assert t.rad_s_to_velocity_units(2 * math.pi) == round(60 / 0.229)  # 1 rev/s = 262 units
    assert t.acceleration_units_to_rad_s2(1) == pytest.approx(214.577 * 2 * math.pi / 3600)
    assert t.watchdog_ms_to_units(100) == 5
    assert t.baud_code(1_000_000) == 3
    assert t.to_signed(0xFFFFFFFF, 4) == -1 and t.to_unsigned(-1, 1) == 0xFF
    reg = t.control_table("XL430-W250")["present_velocity"]
    assert reg.decode(reg.encode(-42)) == -42
    assert t.HardwareError.describe(0x24) == "OVERHEATING|OVERLOAD"
