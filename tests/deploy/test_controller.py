"""The controller's loop on its own, in lockstep against the simulated arm: six CiA 402 drives as
canopen nodes on python-can's virtual bus, MuJoCo behind them, a real ONNX policy in front."""

import time
import uuid

import numpy as np
import pytest
import torch

from hotstick.core import cia402
from hotstick.core.observation import LAYOUT
from hotstick.deploy.can_master import CanMaster
from hotstick.deploy.controller import Controller, ControllerState
from hotstick.deploy.onnx_policy import OnnxPolicy
from hotstick.learn.export import export_policy, policy_metadata
from hotstick.learn.networks import Actor
from hotstick.sim.can_arm import SimulatedArm
from hotstick.sim.episodes import default_scenario

CYCLE_S = 0.01
SCENARIO = default_scenario("liveline")


@pytest.fixture(scope="module")
def policy_path(tmp_path_factory):
    """A small random actor at half speed, exported through the real exporter: it moves the arm."""
    torch.manual_seed(3)
    actor = Actor(LAYOUT.size, (16, 16), speed_fraction=0.5)
    obs = np.random.default_rng(0).normal(size=(200, LAYOUT.size)).astype(np.float32)
    path = tmp_path_factory.mktemp("policy") / "p.onnx"
    export_policy(actor, path, metadata=policy_metadata({}, "per-ddpg", "liveline", 0, {}), parity_obs=obs)
    return path


@pytest.fixture
def rig(policy_path):
    """(controller, arm) on a private virtual bus, episode 0 of the default liveline scenario."""
    channel = f"ctl-{uuid.uuid4().hex[:8]}"
    ep = SCENARIO.episodes[0]
    with SimulatedArm(SCENARIO, ep.q0_rad, channel=channel, cycle_s=CYCLE_S, mode="lockstep") as arm:
        arm.set_target_conductor(ep.target_conductor, ep.target_xyz)
        with CanMaster(channel=channel) as master:
            yield Controller(SCENARIO, ep, OnnxPolicy(policy_path), master, cycle_s=CYCLE_S), arm


def _at(cycle: int, change):
    """A fault hook that applies `change(controller, feedback)` at `cycle` only."""

    def hook(ctl, fb):
        if ctl.cycle == cycle:
            change(ctl, fb)
        return fb, None

    return hook


def test_enabling_brings_every_drive_to_operation_enabled_with_the_first_command_at_the_measured_position(rig):
    ctl, arm = rig
    q_parked = arm.physics.data.qpos[:6].copy()
    ctl.run(0.05)
    assert ctl.telemetry.state[0] == "running"
    # Enabled by the CiA 402 sequence, then switched off at the controlled end.
    assert all(d.state == cia402.State.READY_TO_SWITCH_ON for d in arm.drives)
    # The first setpoint of the run lies within one cycle of motion of where the arm stood.
    first = ctl.telemetry.q_cmd_rad[0]
    assert np.max(np.abs(first - q_parked)) < 1e-3


def test_a_policy_tick_sets_the_command_at_the_policy_rate_and_the_arm_follows(rig):
    ctl, arm = rig
    assert ctl.policy_every == 5  # 20 Hz policy, 100 Hz cycle
    q0 = arm.physics.data.qpos[:6].copy()
    ctl.run(0.3)
    tel = ctl.telemetry.columns()
    running = tel["state"] == "running"
    assert running.all(), [s.cause for s in ctl.stops]
    np.testing.assert_array_equal(np.flatnonzero(tel["policy_tick"]), np.arange(0, 30, 5))
    v = tel["v_nom_rad_s"]
    assert np.abs(v).max() > 0.05  # the policy commands motion
    changed = np.flatnonzero(np.any(np.diff(v, axis=0) != 0, axis=1)) + 1
    assert set(changed) <= set(range(5, 30, 5))  # held between ticks
    moved = np.max(np.abs(arm.physics.data.qpos[:6] - q0))
    assert moved > 1e-3  # the command reached the joints through the layer and the drives
    # Each cycle records what the filter did with the command: its tightest row, and how far it moved it.
    assert len(tel["filter_active"]) == len(tel["filter_status"]) == 30
    assert all(name for name in tel["filter_active"]) and np.all(tel["filter_change_rad_s"] >= 0)
    assert arm.clearance_violations == arm.collisions == arm.limit_violations == 0


def test_a_nan_in_the_feedback_stops_the_arm_and_never_reaches_the_policy(rig):
    ctl, arm = rig

    def nan(c, fb):
        fb.q_rad = fb.q_rad.copy()
        fb.q_rad[1] = np.nan

    ctl.run(1.0, fault_hook=_at(10, nan))
    assert ctl.stops[0].cycle == 10 and ctl.stops[0].cause == "non-finite feedback"
    assert ctl.state == ControllerState.FAULT
    assert np.all(np.isfinite(np.array(ctl.telemetry.q_rad)))  # the observation saw the last setpoint
    assert ctl.stops[0].reaction_cycles is not None  # braked to rest, then FAULT
    assert arm.limit_violations == 0


def test_a_stopped_controller_moves_only_after_a_rearm_whose_first_command_is_the_measured_state(rig):
    ctl, arm = rig

    def jump(c, fb):
        fb.q_rad = fb.q_rad.copy()
        fb.q_rad[0] += 0.5

    ctl.run(1.0, fault_hook=_at(8, jump))
    assert ctl.state == ControllerState.FAULT and ctl.stops[0].cause == "implausible feedback jump"
    with pytest.raises(RuntimeError, match="rearm"):
        ctl.run(0.1)
    ctl.rearm()
    resting = arm.physics.data.qpos[:6].copy()
    n_before = len(ctl.telemetry.q_cmd_rad)
    ctl.run(0.05)
    # The layer restarted from the measured position: the first setpoint is within a cycle of it.
    assert np.max(np.abs(ctl.telemetry.q_cmd_rad[n_before] - resting)) < 1e-3
    assert ctl.telemetry.state[n_before] == "running"


def test_a_slow_lockstep_cycle_is_not_a_silent_controller(rig):
    # Lockstep: a cycle that takes twice the drives' heartbeat consumer time on the wall clock (a
    # loaded machine) must not trip the drives; they count cycles, and the heartbeat goes with them.
    ctl, arm = rig
    ctl.run(0.3, fault_hook=_at(10, lambda c, fb: time.sleep(2 * arm.consumer_timeout_s)))
    assert ctl.stops == [] and set(ctl.telemetry.state) == {"running"}
    assert all(0x8130 not in d.counters.emcy for d in arm.drives)


def test_a_silent_lockstep_controller_is_caught_on_the_drives_clock(rig):
    # The heartbeat stops while SYNCs go on: the drives quick-stop after their consumer time of
    # cycles (0.15 s, 15 cycles at 100 Hz) and the controller sees them leave operation enabled.
    ctl, arm = rig
    ctl.run(1.0, fault_hook=_at(10, lambda c, fb: c.master.pause_heartbeat()))
    assert all(0x8130 in d.counters.emcy for d in arm.drives)
    stop = ctl.stops[0]
    assert stop.cause.startswith(("EMCY 0x8130", "a drive left operation enabled")), stop.cause
    # The last beat went out at or before cycle 10; the stop comes one consumer time of cycles later.
    consumer_cycles = round(arm.consumer_timeout_s / CYCLE_S)
    assert 10 + consumer_cycles - 5 <= stop.cycle <= 10 + consumer_cycles + 2, stop.cycle


def test_lost_feedback_stops_the_arm_and_it_keeps_braking_from_its_setpoints(rig):
    ctl, arm = rig
    ctl.run(1.0, fault_hook=_at(12, lambda c, fb: arm.tamper_feedback(3, "drop")))
    causes = [s.cause for s in ctl.stops]
    assert causes[0] == "feedback timeout", causes
    assert ctl.stops[0].cycle == 12
    assert ctl.state == ControllerState.FAULT
    assert arm.clearance_violations == arm.collisions == arm.limit_violations == 0


@pytest.fixture
def stowed_rig(policy_path):
    """As `rig`, with episode 2 of the default scenario: its arm starts stowed."""
    channel = f"ctl-{uuid.uuid4().hex[:8]}"
    ep = SCENARIO.episodes[2]
    with SimulatedArm(SCENARIO, ep.q0_rad, channel=channel, cycle_s=CYCLE_S, mode="lockstep") as arm:
        arm.set_target_conductor(ep.target_conductor, ep.target_xyz)
        with CanMaster(channel=channel) as master:
            yield Controller(SCENARIO, ep, OnnxPolicy(policy_path), master, cycle_s=CYCLE_S), arm


def test_from_a_stowed_start_the_controller_transfers_to_the_ready_envelope_then_the_policy_drives(stowed_rig):
    from hotstick.safety.transfer import in_ready_envelope

    ctl, arm = stowed_rig
    assert not in_ready_envelope(SCENARIO.episodes[2].q0_rad)
    ctl.run(12.0)
    tel = ctl.telemetry.columns()
    assert ctl.plan.status.value == "ok" and ctl.handoff_cycle is not None
    k = ctl.handoff_cycle
    assert tel["transfer"][:k].all() and not tel["transfer"][k:].any()
    assert not tel["policy_tick"][:k].any() and tel["policy_tick"][k]  # the policy's first tick at the handoff
    assert in_ready_envelope(tel["q_rad"][k])
    assert arm.clearance_violations == arm.collisions == arm.limit_violations == 0


def test_a_start_in_contact_is_refused_before_anything_moves(policy_path):
    import dataclasses

    channel = f"ctl-{uuid.uuid4().hex[:8]}"
    q0 = SCENARIO.episodes[0].q0_rad.copy()
    q0[1] = 0.3  # the upper arm down through the ground
    ep = dataclasses.replace(SCENARIO.episodes[0], q0_rad=q0)
    with (
        SimulatedArm(SCENARIO, q0, channel=channel, cycle_s=CYCLE_S, mode="lockstep") as arm,
        CanMaster(channel=channel) as master,
    ):
        ctl = Controller(SCENARIO, ep, OnnxPolicy(policy_path), master, cycle_s=CYCLE_S)
        ctl.run(1.0)
        assert ctl.state == ControllerState.FAULT and ctl.stops[0].cause.startswith("start refused: ")
        assert "ground" in ctl.stops[0].cause
        assert not ctl.telemetry.t_s  # no cycle ran
        assert all(d.state != cia402.State.OPERATION_ENABLED for d in arm.drives)
