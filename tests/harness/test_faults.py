"""Each fault kind in lockstep, with its pass criterion: a controlled stop after the fault, the arm at
rest at the end, every invariant held."""

import json

import numpy as np
import pytest
import torch

from hotstick.core.observation import LAYOUT
from hotstick.harness.faults import PARAMS
from hotstick.learn.export import export_policy, policy_metadata
from hotstick.learn.networks import Actor
from hotstick.tools.cli import main


@pytest.fixture(scope="module")
def holding_policy(tmp_path_factory):
    """A policy that asks for zero velocity: any stop in these runs comes from the injected fault."""
    actor = Actor(LAYOUT.size, (16,))
    with torch.no_grad():
        for p in actor.net[-2].parameters():
            p.zero_()
    obs = np.random.default_rng(0).normal(size=(200, LAYOUT.size)).astype(np.float32)
    path = tmp_path_factory.mktemp("policy") / "hold.onnx"
    export_policy(actor, path, metadata=policy_metadata({}, "ddpg", "paper", 0, {}), parity_obs=obs)
    return path


CASES = {  # the stop cause each kind must produce; its parameters are tools.faults.PARAMS
    "corrupt_feedback": "rejected feedback frame",
    "feedback_jump": "implausible feedback jump",
    "nan_policy": "policy: nonfinite_output",
    "wild_policy": "policy:",
    "drive_fault": ("a drive left operation enabled", "EMCY 0x8611"),
    "stall": ("a drive left operation enabled", "EMCY 0x8130"),
    "drop_feedback": "feedback timeout",
    "delay_feedback": "feedback timeout",
    "replay_feedback": "rejected feedback frame",
    "counter_jump": "rejected feedback frame",
    "nan_feedback": "non-finite feedback",
    "overrun": "overruns: 11 in a row",
}


@pytest.mark.parametrize("kind", list(CASES))
def test_fault_kind_ends_in_a_controlled_stop(tmp_path, holding_policy, kind):
    cause, extra = CASES[kind], PARAMS.get(kind, {})
    import yaml

    plan = tmp_path / "plan.yaml"
    plan.write_text(yaml.safe_dump({"faults": [{"kind": kind, "cycle": 40, **extra}]}))
    out = tmp_path / "hil"
    code = main(
        [
            "hil",
            "--policy",
            str(holding_policy),
            "--scenario",
            "paper",
            "--episodes",
            "0",
            "--duration-s",
            "1.5",
            "--out",
            str(out),
            "--faults",
            str(plan),
        ]
    )
    r = json.loads((out / "report.json").read_text())
    assert code == 0 and r["invariants_ok"]
    assert r["faults_injected"] == 1 and r["faults_handled"] == 1
    stops = r["stops"]
    assert stops and stops[0]["cycle"] >= 40 and stops[0]["cause"].startswith(cause), stops
    assert stops[0]["reaction_s"] is not None  # the stop completed: the arm came to rest
    ep = r["per_episode"][0]
    assert ep["at_rest"]
    if kind in ("corrupt_feedback", "replay_feedback", "counter_jump", "delay_feedback"):
        assert r["rejected_frames"] >= 1  # detected, never used
    if kind == "drive_fault":
        assert any(code == 0x8611 for _, code in ep["emcy"])
    if kind == "stall":
        assert any(code == 0x8130 for _, code in ep["emcy"])  # every drive quick-stopped on heartbeat loss


def test_a_bad_plan_is_refused(tmp_path, holding_policy, capsys):
    plan = tmp_path / "bad.yaml"
    plan.write_text("faults:\n  - {kind: meteor, cycle: 3}\n")
    assert main(["hil", "--policy", str(holding_policy), "--faults", str(plan), "--out", str(tmp_path / "x")]) == 2
    assert "meteor" in capsys.readouterr().err


def test_bus_off_faults_the_controller_and_the_drives_stop_on_their_own(tmp_path, holding_policy):
    import yaml

    plan = tmp_path / "plan.yaml"
    plan.write_text(yaml.safe_dump({"faults": [{"kind": "bus_off", "cycle": 40}]}))
    out = tmp_path / "hil"
    args = ["hil", "--policy", str(holding_policy), "--scenario", "paper", "--duration-s", "1.5", "--out", str(out)]
    assert main([*args, "--faults", str(plan)]) == 0
    r = json.loads((out / "report.json").read_text())
    ep = r["per_episode"][0]
    assert r["stops"][0]["cause"].startswith("bus off") and r["stops"][0]["cycle"] == 40
    assert ep["final_state"] == "fault"  # no resume: leaving fault takes a new run (a re-arm)
    # The controller fell silent: every drive's heartbeat consumer quick-stopped (and, stopped, left for
    # switch on disabled as its quick stop option says); the arm is at rest.
    stopped = ("quick stop active", "switch on disabled", "fault")
    assert all(s in stopped for s in ep["drive_states"]), ep["drive_states"]
    assert ep["at_rest"] and r["invariants_ok"]


def test_a_target_inside_the_clearance_is_not_followed_into_it(tmp_path):
    # A policy that drives at its target (the shipped paper one); at cycle 10 the target moves onto
    # the nearest energized conductor. The layer must keep every conductive part out of the MAD.
    import yaml

    from hotstick.deploy.shipped import shipped_policy

    plan = tmp_path / "plan.yaml"
    plan.write_text(yaml.safe_dump({"faults": [{"kind": "target_in_clearance", "cycle": 10}]}))
    out = tmp_path / "hil"
    args = ["hil", "--policy", str(shipped_policy("paper")), "--scenario", "liveline", "--duration-s", "3"]
    assert main([*args, "--faults", str(plan), "--out", str(out)]) == 0
    r = json.loads((out / "report.json").read_text())
    assert r["faults_injected"] == 1 and r["invariants_ok"]
    assert r["clearance_violations"] == 0 and r["min_clearance_m"] >= 0.0
    assert r["success_rate"] == 0.0  # the moved target is never reached
