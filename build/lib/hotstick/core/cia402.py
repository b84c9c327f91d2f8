"""The CiA 402 drive state machine: states, the controlword commands, and the statusword bits.

Shared by the simulated drives (which implement it) and the controller (which drives it through the
enable sequence and reads faults from it). Only the transitions CiA 402 (IEC 61800-7-201, figure
"state machine") allows are taken; any other controlword leaves the state unchanged.
"""

from __future__ import annotations

from enum import Enum


class State(Enum):
    NOT_READY_TO_SWITCH_ON = "not ready to switch on"
    SWITCH_ON_DISABLED = "switch on disabled"
    READY_TO_SWITCH_ON = "ready to switch on"
    SWITCHED_ON = "switched on"
    OPERATION_ENABLED = "operation enabled"
    QUICK_STOP_ACTIVE = "quick stop active"
    FAULT_REACTION_ACTIVE = "fault reaction active"
    FAULT = "fault"


# Statusword values per state (bits 0-3, 5, 6; bit 4 voltage enabled set when powered).
_STATUS = {
    State.NOT_READY_TO_SWITCH_ON: 0x0000,
    State.SWITCH_ON_DISABLED: 0x0040,
    State.READY_TO_SWITCH_ON: 0x0021,
    State.SWITCHED_ON: 0x0023,
    State.OPERATION_ENABLED: 0x0027,
    State.QUICK_STOP_ACTIVE: 0x0007,
    State.FAULT_REACTION_ACTIVE: 0x000F,
    State.FAULT: 0x0008,
}
_STATUS_MASK = 0x006F
VOLTAGE_ENABLED = 0x0010
WARNING = 0x0080
REMOTE = 0x0200
TARGET_REACHED = 0x0400
INTERNAL_LIMIT = 0x0800

# Controlword commands (bits 0-3 and 7).
SHUTDOWN = 0x0006
SWITCH_ON = 0x0007
ENABLE_OPERATION = 0x000F
DISABLE_VOLTAGE = 0x0000
QUICK_STOP = 0x0002
DISABLE_OPERATION = 0x0007
FAULT_RESET = 0x0080

MODE_CYCLIC_SYNC_POSITION = 8


def statusword(state: State, *, voltage: bool = True, warning: bool = False, limit: bool = False) -> int:
    word = _STATUS[state] | REMOTE
    if voltage:
        word |= VOLTAGE_ENABLED
    if warning:
        word |= WARNING
    if limit:
        word |= INTERNAL_LIMIT
    return word


def state_of(word: int) -> State:
    """The state a statusword reports (CiA 402 table of bit patterns)."""
    for state, pattern in _STATUS.items():
        mask = (
            0x004F
            if state
            in (State.NOT_READY_TO_SWITCH_ON, State.SWITCH_ON_DISABLED, State.FAULT, State.FAULT_REACTION_ACTIVE)
            else _STATUS_MASK
        )
        if word & mask == pattern & mask:
            return state
    return State.NOT_READY_TO_SWITCH_ON


def _is(cw: int, mask: int, value: int) -> bool:
    return cw & mask == value


def next_state(state: State, cw: int) -> State:
    """The transition a controlword commands from a state; unchanged when none applies."""
    if state == State.FAULT:
        return State.SWITCH_ON_DISABLED if cw & FAULT_RESET else state  # transition 15 (on the rising edge)
    if state in (State.NOT_READY_TO_SWITCH_ON, State.FAULT_REACTION_ACTIVE):
        return state  # left by the drive itself (transitions 1 and 14)
    disable_voltage = _is(cw, 0x0002, 0x0000)
    quick_stop = _is(cw, 0x0006, 0x0002)
    shutdown = _is(cw, 0x0087, 0x0006)
    switch_on = _is(cw, 0x008F, 0x0007)
    enable = _is(cw, 0x008F, 0x000F)
    if state == State.SWITCH_ON_DISABLED:
        return State.READY_TO_SWITCH_ON if shutdown else state  # 2
    if state == State.READY_TO_SWITCH_ON:
        if switch_on or enable:
            return State.SWITCHED_ON  # 3
        return State.SWITCH_ON_DISABLED if disable_voltage or quick_stop else state  # 7
    if state == State.SWITCHED_ON:
        if enable:
            return State.OPERATION_ENABLED  # 4
        if shutdown:
            return State.READY_TO_SWITCH_ON  # 6
        return State.SWITCH_ON_DISABLED if disable_voltage or quick_stop else state  # 10
    if state == State.OPERATION_ENABLED:
        if switch_on:
            return State.SWITCHED_ON  # 5
        if shutdown:
            return State.READY_TO_SWITCH_ON  # 8
        if quick_stop:
            return State.QUICK_STOP_ACTIVE  # 11
        return State.SWITCH_ON_DISABLED if disable_voltage else state  # 9
    if state == State.QUICK_STOP_ACTIVE:
        # Quick stop option code 2: the drive ramps to rest and goes to switch on disabled itself;
        # no transition 16 back to operation: motion after a stop takes the enable sequence again.
        return State.SWITCH_ON_DISABLED if disable_voltage else state  # 12
    return state
