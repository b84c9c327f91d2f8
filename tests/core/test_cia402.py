import itertools

from hotstick.core import cia402
from hotstick.core.cia402 import State, next_state, state_of, statusword

ENABLE_SEQUENCE = [cia402.SHUTDOWN, cia402.SWITCH_ON, cia402.ENABLE_OPERATION]


def test_enable_sequence_reaches_operation_enabled():
    s = State.SWITCH_ON_DISABLED
    for cw in ENABLE_SEQUENCE:
        s = next_state(s, cw)
    assert s == State.OPERATION_ENABLED


def test_statusword_reports_each_state():
    for s in State:
        assert state_of(statusword(s)) == s
        assert state_of(statusword(s, warning=True, limit=True)) == s


def test_only_legal_transitions_happen():
    legal = {
        State.SWITCH_ON_DISABLED: {State.READY_TO_SWITCH_ON},
        State.READY_TO_SWITCH_ON: {State.SWITCHED_ON, State.SWITCH_ON_DISABLED},
        State.SWITCHED_ON: {State.OPERATION_ENABLED, State.READY_TO_SWITCH_ON, State.SWITCH_ON_DISABLED},
        State.OPERATION_ENABLED: {
            State.SWITCHED_ON,
            State.READY_TO_SWITCH_ON,
            State.QUICK_STOP_ACTIVE,
            State.SWITCH_ON_DISABLED,
        },
        State.QUICK_STOP_ACTIVE: {State.SWITCH_ON_DISABLED},
        State.FAULT: {State.SWITCH_ON_DISABLED},
        State.NOT_READY_TO_SWITCH_ON: set(),
        State.FAULT_REACTION_ACTIVE: set(),
    }
    for s, cw in itertools.product(State, range(0x100)):
        t = next_state(s, cw)
        assert t == s or t in legal[s], (s, hex(cw), t)


def test_quick_stop_and_fault_need_the_enable_sequence_again():
    s = next_state(State.OPERATION_ENABLED, cia402.QUICK_STOP)
    assert s == State.QUICK_STOP_ACTIVE
    assert next_state(s, cia402.ENABLE_OPERATION) == State.QUICK_STOP_ACTIVE  # no shortcut back to motion
    assert next_state(State.FAULT, cia402.ENABLE_OPERATION) == State.FAULT
    assert next_state(State.FAULT, cia402.FAULT_RESET) == State.SWITCH_ON_DISABLED
