"""The shipped EDS is the CAN contract's object dictionary: canopen reads it, and its PDO mappings
describe exactly the frames core.can_frames packs."""

from pathlib import Path

import canopen

from hotstick.core import cia402
from hotstick.core.can_frames import COMMAND_BASE, FEEDBACK_BASE, VELOCITY_BASE

EDS = Path(__file__).resolve().parents[2] / "core" / "assets" / "hotstick_cia402_drive.eds"


def _mapping(od, index):
    rec = od[index]
    n = rec[0].default
    out = []
    for sub in range(1, n + 1):
        v = rec[sub].default
        out.append((v >> 16, (v >> 8) & 0xFF, v & 0xFF))  # index, subindex, bits
    return out


def test_canopen_reads_it_for_every_node_id():
    for node in range(1, 7):
        od = canopen.import_od(str(EDS), node_id=node)
        assert od[0x1000].default == 0x00020192  # CiA 402 drive profile, servo
        assert od[0x1400][1].default == COMMAND_BASE + node
        assert od[0x1800][1].default == FEEDBACK_BASE + node
        assert od[0x1801][1].default == VELOCITY_BASE + node
        assert od[0x1014].default == 0x80 + node
        assert od[0x6060].default == cia402.MODE_CYCLIC_SYNC_POSITION


def test_pdo_mappings_are_the_8_byte_protected_frames():
    od = canopen.import_od(str(EDS), node_id=1)
    command = _mapping(od, 0x1600)
    feedback = _mapping(od, 0x1A00)
    velocity = _mapping(od, 0x1A01)
    assert command == [(0x6040, 0, 16), (0x607A, 0, 32), (0x2001, 0, 8), (0x2002, 0, 8)]
    assert feedback == [(0x6041, 0, 16), (0x6064, 0, 32), (0x2011, 0, 8), (0x2012, 0, 8)]
    assert velocity == [(0x606C, 0, 32), (0x603F, 0, 16), (0x2021, 0, 8), (0x2022, 0, 8)]
    for m in (command, feedback, velocity):
        assert sum(bits for _, _, bits in m) == 64


def test_the_dummy_the_fd_feedback_maps_for_its_reserved_bytes_is_declared():
    # On CAN FD, TPDO1 maps 16 reserved bits to the dummy UNSIGNED16 object 0x0006 (docs/hil.md).
    od = canopen.import_od(str(EDS), node_id=1)
    assert 0x0006 in od and od[0x0006].data_type == 0x0006
