import json

import numpy as np
import pytest
import torch

from hotstick.core.observation import LAYOUT
from hotstick.learn.export import export_policy, policy_metadata
from hotstick.learn.networks import Actor
from hotstick.tools.cli import main


@pytest.fixture(scope="module")
def small_policy(tmp_path_factory):
    """A small random actor exported through the real exporter."""
    torch.manual_seed(0)
    actor = Actor(LAYOUT.size, (32, 32))
    obs = np.random.default_rng(0).normal(size=(300, LAYOUT.size)).astype(np.float32)
    path = tmp_path_factory.mktemp("policy") / "p.onnx"
    export_policy(actor, path, metadata=policy_metadata({}, "per-ddpg", "paper", 0, {}), parity_obs=obs)
    return path


def test_hil_runs_the_whole_path_and_writes_the_report(tmp_path, small_policy):
    out = tmp_path / "hil"
    code = main(
        [
            "hil",
            "--policy",
            str(small_policy),
            "--scenario",
            "paper",
            "--episodes",
            "0",
            "--duration-s",
            "1.0",
            "--out",
            str(out),
        ]
    )
    r = json.loads((out / "report.json").read_text())
    for key in (
        "episodes",
        "success_rate",
        "clearance_violations",
        "collisions",
        "limit_violations",
        "min_clearance_m",
        "faults_injected",
        "faults_handled",
        "stops",
        "cycle_time_us",
        "deadline_misses",
        "bus_load",
        "invariants_ok",
        "line_contact_episodes",
    ):
        assert key in r, key
    assert r["line_contact_episodes"] == int(r["per_episode"][0]["line_contact_steps"] > 0)
    assert all("tool_on_line" in s for s in r["stops"])
    assert code == (0 if r["invariants_ok"] else 1)
    assert r["invariants_ok"]
    # 6 commands, SYNC and 12 feedback frames a cycle at the default 100 Hz, plus 7 heartbeats (docs/hil.md).
    from hotstick.core.can_frames import classic_frame_bits

    per_cycle = 18 * classic_frame_bits(8) + classic_frame_bits(0)
    heartbeats = 6 / 0.1 + 1 / 0.05  # the drives at 100 ms, the controller at 50 ms
    expected = (per_cycle / r["cycle_s"] + heartbeats * classic_frame_bits(1)) / 1e6
    assert r["cycle_s"] == 0.01 and abs(r["bus_load"] - expected) < 0.03, (r["bus_load"], expected)
    log = (out / "bus-0.log").read_text().splitlines()
    assert log and all(line.startswith("(") for line in log)  # candump format
    assert any(" 080#" in line for line in log) and any(" 181#" in line for line in log)
    for png in ("clearance.png", "joints.png", "cycle_time.png", "bus_load.png"):
        assert (out / png).stat().st_size > 2000
    tel = np.load(out / "telemetry-0.npz")
    assert tel["q_rad"].shape[1] == 6 and len(tel["t_s"]) == r["per_episode"][0]["cycles"]
    # The filter's per-cycle record, summarized by outcome over every cycle of the run.
    from hotstick.harness.filter_interventions import filter_interventions

    summary = filter_interventions(out)
    assert sum(g["episodes"] for g in summary.values()) == len(r["per_episode"])
    assert sum(g["cycles"] for g in summary.values()) == sum(e["cycles"] for e in r["per_episode"])
    for g in summary.values():
        assert 0 <= g["change_rad_s"]["p50"] <= g["change_rad_s"]["p99"] and 0 <= g["changed_over_large"] <= 1
        assert not g["tightest_rows"] or abs(sum(g["tightest_rows"].values()) - 1) < 1e-9


@pytest.mark.parametrize("arm_process", ["off", "on"])
def test_realtime_mode_runs_on_the_wall_clock(tmp_path, small_policy, arm_process, capsys):
    # The physics on its own clock (a thread here, or a process of its own on the udp_multicast bus),
    # the controller on a fixed-rate schedule: the report carries the realtime figures (no wall-clock
    # time is asserted: shared machines are noisy).
    out = tmp_path / "rt"
    args = ["hil", "--policy", str(small_policy), "--scenario", "paper", "--duration-s", "1.0"]
    code = main([*args, "--mode", "realtime", "--arm-process", arm_process, "--out", str(out)])
    assert (out / "report.json").exists(), capsys.readouterr().err  # the harness's own error, if any
    r = json.loads((out / "report.json").read_text())
    assert code == 0 and r["invariants_ok"] and r["mode"] == "realtime"
    assert r["arm_process"] == (arm_process == "on") and r["per_episode"][0]["physics_steps"] > 0
    # The candump log holds both sides: the controller's commands and SYNC, the drives' feedback.
    cobs = {line.split()[2].split("#")[0] for line in (out / "bus-0.log").read_text().splitlines()}
    assert {"080", "201", "181"} <= cobs, sorted(cobs)[:20]
    cycles = r["per_episode"][0]["cycles"]
    assert 0 < cycles <= 1.0 / r["cycle_s"]
    tel = np.load(out / "telemetry-0.npz")
    assert np.all(np.diff(tel["wall_s"]) > 0)  # one cycle start per period, in order
    assert set(r["period_jitter_us"]) == {"p50", "p99", "max"}
    assert r["deadline_misses"] == r["per_episode"][0]["overruns"]
    # What the hypervisor took while the loop ran is on record beside the misses it causes.
    assert r["cpu_steal"] is None or 0.0 <= r["cpu_steal"] <= 1.0
    assert r["cpu_steal"] == pytest.approx(r["per_episode"][0]["cpu_steal"])
    # Both sides asked for SCHED_FIFO (the default --rt-priority); what they got is on record.
    assert set(r["scheduling"]) == {"controller", "arm"}
    assert all(v.startswith(("SCHED_FIFO 50", "SCHED_OTHER (")) for v in r["scheduling"].values())


@pytest.mark.parametrize("mode", ["lockstep", "realtime"])
def test_can_fd_carries_the_cyclic_data_in_one_frame_per_drive_each_way(tmp_path, small_policy, mode):
    # Lockstep on python-can's virtual bus at 500 Hz, and realtime with the arm in its own process on
    # the udp_multicast bus: every cyclic frame is an FD frame with the bit rate switched, TPDO2 is
    # gone, the feedback frame is 16 bytes, none is refused, the invariants hold, and the bus load is
    # what the FD frames' timing gives: under the 70 % ceiling that classic CAN exceeds at this rate.
    from hotstick.core.can_frames import BusConfig

    out = tmp_path / "fd"
    hz = 500 if mode == "lockstep" else 250
    args = ["hil", "--policy", str(small_policy), "--scenario", "paper", "--duration-s", "0.5", "--out", str(out)]
    code = main([*args, "--can-fd", "--cycle-hz", str(hz), "--mode", mode])
    r = json.loads((out / "report.json").read_text())
    assert code == 0 and r["invariants_ok"], r["stops"]
    assert r["can"] == {"fd": True, "bitrate": 1_000_000, "data_bitrate": 5_000_000}
    assert r["rejected_frames"] == 0 and r["per_episode"][0]["cycles"] > 0
    frames = [line.split()[2] for line in (out / "bus-0.log").read_text().splitlines()]
    feedback = [f for f in frames if f.startswith("181")]
    commands = [f for f in frames if f.startswith("201")]
    assert feedback and commands and not any(f.startswith("281") for f in frames)
    # candump's FD notation: ID##<flags><data>, flags 1 = bit rate switch; 16 bytes are 32 hex digits.
    assert all(f.startswith("181##1") and len(f.split("##")[1]) == 1 + 32 for f in feedback)
    assert all(f.startswith("201##1") and len(f.split("##")[1]) == 1 + 16 for f in commands)
    if mode == "lockstep":
        bus = BusConfig(1_000_000, 5_000_000)
        per_cycle = 6 * bus.frame_time_s(8, True) + 6 * bus.frame_time_s(16, True) + bus.frame_time_s(0, False)
        expected = per_cycle * hz + (6 / 0.1 + 1 / 0.05) * bus.frame_time_s(1, False)
        assert abs(r["bus_load"] - expected) < 0.03 and r["bus_load"] <= 0.7, (r["bus_load"], expected)
        classic = BusConfig()
        assert (18 * classic.frame_time_s(8, False) + classic.frame_time_s(0, False)) * hz > 1.0


def test_realtime_runs_withshort_gil_slices_and_restores_them():
    import sys

    from hotstick.harness.hil import short_gil_slices

    before = sys.getswitchinterval()
    with short_gil_slices(True):
        assert sys.getswitchinterval() < 1e-3 < before  # shorter than a 4 ms cycle's share
    assert sys.getswitchinterval() == before
    with short_gil_slices(False):
        assert sys.getswitchinterval() == before
