"""The filter and the layer on stored hard cycles (tests/safety/cases.npz, recorded by
tools/record_safety_cases.py from adversarial episodes): the most OSQP iterations, the tightest slack,
and cycles where the monitor refused a setpoint. Each is replayed on a freshly built filter."""

import json
from collections import Counter
from pathlib import Path

import numpy as np
import pytest

from hotstick.core.kinematics import Kinematics
from hotstick.core.robot import DDQ_MAX_RAD_S2, DQ_MAX_RAD_S, Q_MAX_RAD, RobotDescription
from hotstick.core.scenario import parse_scenario
from hotstick.core.scene import SceneGeometry
from hotstick.safety.filter import FilterStatus, SafetyConfig
from hotstick.safety.layer import SafetyLayer

CASES = np.load(Path(__file__).with_name("cases.npz"))
_layers: dict[tuple[int, int], SafetyLayer] = {}


def _layer(scene: int, target: int) -> SafetyLayer:
    if (scene, target) not in _layers:
        sc = parse_scenario(json.loads(str(CASES["scenarios"][scene])))
        kin = Kinematics(RobotDescription(tool=sc.tool))
        _layers[scene, target] = SafetyLayer(
            kin,
            SceneGeometry.from_scenario(sc),
            position_uncertainty_m=sc.position_uncertainty_m,
            target_conductor=target,
            config=SafetyConfig(),
        )
    return _layers[scene, target]


def test_the_stored_cases_cover_the_hard_kinds():
    kinds = Counter(str(w) for w in CASES["why"])
    assert kinds["most iterations"] > 10 and kinds["tightest slack"] > 10
    assert len(CASES["scenarios"]) >= 10


@pytest.mark.parametrize("i", range(len(CASES["q"])))
def test_stored_case(i):
    layer = _layer(int(CASES["scene"][i]), int(CASES["target"][i]))
    f = layer.filter
    q, dq, ddq, v_nom, v_prev = (CASES[k][i] for k in ("q", "dq", "ddq", "v_nom", "v_prev"))
    f.reset()
    r = f.filter(q, v_nom, v_prev, dq, ddq)
    # Feasible by construction: these cycles were solved when recorded and must be solved now.
    assert r.status != FilterStatus.FALLBACK, r.reason
    v = r.command_rad_s
    assert np.all(np.isfinite(v)) and np.all(np.abs(v) <= DQ_MAX_RAD_S + 1e-9)
    if r.stop_cycle:  # the stop look-ahead: zero for one cycle, the setpoint follows its own stop
        assert not v.any()
    else:
        assert np.all(np.abs(v - v_prev) <= 3 * DDQ_MAX_RAD_S2 * f.cfg.cycle_s + 1e-9)
        lo, hi = f.joint_bounds(q, v_prev, v_nom, dq, ddq)
        assert np.all(v >= lo - 1e-9) and np.all(v <= hi + 1e-9)
    # The whole layer from that setpoint: a finite, in-limit setpoint, or a brake with a cause.
    layer.rearm(q, dq)
    out = layer.step(v_nom)
    sp = out.setpoint
    assert np.all(np.isfinite(sp.q_rad)) and np.all(np.abs(sp.q_rad) <= Q_MAX_RAD)
    assert np.all(np.abs(sp.dq_rad_s) <= DQ_MAX_RAD_S * (1 + 1e-6))
    assert not out.braking or out.cause
