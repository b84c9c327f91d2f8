"""The monitor's broad phase (`safety.stop_check`) against every row evaluated at the stop's samples:
the same verdict, lowest slack and stop on setpoints driven at the stored hard cycles' scenes, and the
same rising thresholds out of a tight start."""

from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from hotstick.core.robot import DQ_MAX_RAD_S, N_JOINTS
from hotstick.core.smoothing import JerkLimitedSmoother, Setpoint, SmoothStatus
from hotstick.safety.filter import SafetyConfig

from .held_out import held_out_scene, stored_starts

CASES = np.load(Path(__file__).with_name("cases.npz"))
SCENES = sorted({(int(s), int(t)) for s, t in zip(CASES["scene"], CASES["target"], strict=True)})[:6]


def _monitors(held):
    return [held.layer(replace(SafetyConfig(), broad_phase=on)).monitor for on in (True, False)]


@pytest.mark.parametrize(("scene", "target"), SCENES)
def test_the_monitor_checks_as_with_every_row_evaluated(scene, target):
    held = held_out_scene(str(CASES["scenarios"][scene]), target)
    fast, every = _monitors(held)
    i = next(k for k in range(len(CASES["q"])) if (int(CASES["scene"][k]), int(CASES["target"][k])) == (scene, target))
    smoother = JerkLimitedSmoother(SafetyConfig().cycle_s)
    smoother.reset(CASES["q"][i], CASES["dq"][i])
    for m in (fast, every):
        m.rearm(CASES["q"][i])
    rng = np.random.default_rng(scene)
    command, refused, skipped = np.zeros(N_JOINTS), 0, 0
    for cycle in range(600):
        if cycle % 25 == 0:
            command = rng.uniform(-1.0, 1.0, N_JOINTS) * DQ_MAX_RAD_S
        previous = smoother.state
        status, sp = smoother.step(command)
        assert status == SmoothStatus.OK
        a, b = fast.check(sp, previous), every.check(sp, previous)
        assert (a.ok, a.reason, a.min_slack_m, a.stop_time_s) == (b.ok, b.reason, b.min_slack_m, b.stop_time_s)
        assert every.rows_evaluated == len(every.rows.d_min[every.rows.active])
        skipped += every.rows_evaluated - fast.rows_evaluated
        refused += not a.ok
        if not a.ok:  # go on from where the setpoint was, as after a backup
            smoother.state = previous
    # Setpoints anywhere near the stored cycles at up to full speed: long stops, across hazards.
    for _ in range(1500):
        q = CASES["q"][i] + rng.normal(0.0, 0.4, N_JOINTS)
        dq = rng.uniform(-1.0, 1.0, N_JOINTS) * DQ_MAX_RAD_S
        sp = Setpoint(q, dq, np.zeros(N_JOINTS))
        a, b = fast.check(sp, sp), every.check(sp, sp)
        assert (a.ok, a.reason, a.min_slack_m, a.stop_time_s) == (b.ok, b.reason, b.min_slack_m, b.stop_time_s)
        skipped += every.rows_evaluated - fast.rows_evaluated
        refused += not a.ok
    assert skipped > 0 and refused > 0


def test_a_tight_starts_thresholds_rise_as_with_every_row_evaluated():
    tight = 0
    for case in stored_starts("tight_starts"):
        held = held_out_scene(case["scenario"], case["target_conductor"])
        layers = [held.layer(replace(SafetyConfig(), broad_phase=on)) for on in (True, False)]
        q0, v = np.array(case["q0_rad"]), np.array(case["nominal_rad_s"])
        for layer in layers:
            layer.rearm(q0)
        tight += layers[0].monitor.tight
        for _ in range(300):
            a, b = (layer.step(v) for layer in layers)
            assert np.array_equal(a.setpoint.q_rad, b.setpoint.q_rad)
            assert np.array_equal(layers[0].monitor.thresholds_m, layers[1].monitor.thresholds_m)
    assert tight  # a start inside the monitor's threshold: its closest samples raise the threshold
