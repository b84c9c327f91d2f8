"""The broad phase of the filter's cycle evaluation against every row evaluated (`safety.cycle_terms`):
on the stored hard cycles (tests/safety/cases.npz) and on fast, perturbed cycles around them, the
rows that can bind, their QP rows, the slacks, the box and the flags are the same to the bit, and so
are the layer's setpoints over a run of commands."""

from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from hotstick.core.robot import DQ_MAX_RAD_S, N_JOINTS
from hotstick.safety.cycle_terms import OUTPUTS
from hotstick.safety.filter import SafetyConfig

from .held_out import held_out_scene

CASES = np.load(Path(__file__).with_name("cases.npz"))
SCENES = sorted({(int(s), int(t)) for s, t in zip(CASES["scene"], CASES["target"], strict=True)})[:8]
EXACT = ("slack", "box_l", "box_u", "qvec", "lo", "hi", "aim")


def _filters(scene: int, target: int):
    held = held_out_scene(str(CASES["scenarios"][scene]), target)
    return held, held.filter(SafetyConfig()), held.filter(SafetyConfig(broad_phase=False))


def _cycles(scene: int, target: int, rng: np.random.Generator):
    """The stored cycles of this scene, each moved: another pose nearby, fast joints, any acceleration;
    then poses farther off at up to full speed (long stops, across hazards)."""
    mine = [i for i in range(len(CASES["q"])) if (int(CASES["scene"][i]), int(CASES["target"][i])) == (scene, target)]
    for i in mine:
        q, dq, ddq, v_nom, v_prev = (CASES[k][i].copy() for k in ("q", "dq", "ddq", "v_nom", "v_prev"))
        yield q, v_prev, v_nom, dq, ddq
        for _ in range(40):
            v = np.clip(v_prev + rng.normal(0.0, 0.6, N_JOINTS), -DQ_MAX_RAD_S, DQ_MAX_RAD_S)
            yield (
                q + rng.normal(0.0, 0.08, N_JOINTS),
                v,
                rng.uniform(-1.0, 1.0, N_JOINTS) * DQ_MAX_RAD_S,
                v + rng.normal(0.0, 0.02, N_JOINTS),
                rng.normal(0.0, 3.0, N_JOINTS),
            )
    for _ in range(600):
        i = mine[int(rng.integers(len(mine)))]
        v = rng.uniform(-1.0, 1.0, N_JOINTS) * DQ_MAX_RAD_S
        yield CASES["q"][i] + rng.normal(0.0, 0.4, N_JOINTS), v, -v, v, np.zeros(N_JOINTS)


@pytest.mark.parametrize(("scene", "target"), SCENES)
def test_the_broad_phase_gives_the_reference_on_every_row_that_can_bind(scene, target):
    _, fast, every = _filters(scene, target)
    rng = np.random.default_rng(scene)
    skipped = 0
    for q, v_prev, v_nom, dq, ddq in _cycles(scene, target, rng):
        a = dict(zip(OUTPUTS, every.cycle_terms(q, v_prev, v_nom, dq, ddq), strict=True))
        b = dict(zip(OUTPUTS, fast.cycle_terms(q, v_prev, v_nom, dq, ddq), strict=True))
        live = np.flatnonzero(a["excess"] > 0.0)
        assert np.array_equal(live, np.flatnonzero(b["excess"] > 0.0))
        for key in EXACT:
            assert np.array_equal(a[key], b[key]), key
        for key in ("rhs", "rhs_braking"):
            assert np.array_equal(a[key][live], b[key][live]), key
        assert np.array_equal(a["rows"].reshape(-1, N_JOINTS)[live], b["rows"].reshape(-1, N_JOINTS)[live])
        assert np.array_equal(a["flags"][[0, 1, 3]], b["flags"][[0, 1, 3]])
        assert np.isfinite(a["flags"][2]) and np.isfinite(b["flags"][2])
        assert a["flags"][4] == len(a["slack"])  # the reference evaluates every row
        skipped += int(a["flags"][4] - b["flags"][4])
    assert skipped > 0  # otherwise this compares the reference with itself


def test_non_finite_input_evaluates_every_row_and_is_refused():
    _, fast, _ = _filters(*SCENES[0])
    q = CASES["q"][0].copy()
    q[2] = np.nan
    terms = dict(zip(OUTPUTS, fast.cycle_terms(q, *(np.zeros(N_JOINTS),) * 4), strict=True))
    assert terms["flags"][4] == len(terms["slack"]) and not np.isfinite(terms["flags"][2])
    r = fast.filter(q, np.zeros(N_JOINTS), np.zeros(N_JOINTS))
    assert r.reason == "non-finite state"


def test_non_finite_inputs_give_the_references_flags():
    _, fast, every = _filters(*SCENES[0])
    i = int(np.flatnonzero(CASES["scene"] == SCENES[0][0])[0])
    q, dq, ddq, v_nom, v_prev = (CASES[k][i].copy() for k in ("q", "dq", "ddq", "v_nom", "v_prev"))
    for which in range(5):  # q, v_prev, v_nom, dq, ddq in turn
        args = [q.copy(), v_prev.copy(), v_nom.copy(), dq.copy(), ddq.copy()]
        args[which][which] = np.nan
        a = dict(zip(OUTPUTS, every.cycle_terms(*args), strict=True))
        b = dict(zip(OUTPUTS, fast.cycle_terms(*args), strict=True))
        assert not np.isfinite(a["flags"][2]) and not np.isfinite(b["flags"][2])
        assert np.array_equal(np.flatnonzero(a["excess"] > 0), np.flatnonzero(b["excess"] > 0))
        r = fast.filter(args[0], args[2], args[1], args[3], args[4])
        assert r.status.name == "FALLBACK" and r.reason.startswith("non-finite")


@pytest.mark.parametrize(("scene", "target"), SCENES[:2])
def test_the_layer_sends_the_same_setpoints_with_and_without_the_broad_phase(scene, target):
    held = held_out_scene(str(CASES["scenarios"][scene]), target)
    layers = [held.layer(replace(SafetyConfig(), broad_phase=on)) for on in (True, False)]
    i = next(k for k in range(len(CASES["q"])) if (int(CASES["scene"][k]), int(CASES["target"][k])) == (scene, target))
    rng = np.random.default_rng(7)
    for layer in layers:
        layer.rearm(CASES["q"][i])
    nominal = np.zeros(N_JOINTS)
    moved = 0.0
    for cycle in range(1500):
        if cycle % 25 == 0:  # a policy step: a new command, often straight at a hazard or a limit
            nominal = rng.uniform(-1.0, 1.0, N_JOINTS) * DQ_MAX_RAD_S
        a, b = (layer.step(nominal) for layer in layers)
        assert np.array_equal(a.setpoint.q_rad, b.setpoint.q_rad) and np.array_equal(
            a.setpoint.dq_rad_s, b.setpoint.dq_rad_s
        )
        assert (a.braking, a.cause, a.backup) == (b.braking, b.cause, b.backup)
        moved += float(np.abs(a.setpoint.dq_rad_s).sum())
        if a.braking:
            for layer in layers:
                layer.rearm(layer.smoother.state.q_rad)
    assert moved > 0.0
