import json

import numpy as np
import torch

from core.observation import LAYOUT
from learn.export import export_policy, policy_metadata
from learn.networks import Actor
from tools.cli import main


def test_hil_runs_the_whole_path_and_writes_the_report(tmp_path):
    torch.manual_seed(0)
    actor = Actor(LAYOUT.size, (32, 32))
    obs = np.random.default_rng(0).normal(size=(300, LAYOUT.size)).astype(np.float32)
    export_policy(actor, tmp_path / "p.onnx", metadata=policy_metadata({}, "per-ddpg", "paper", 0, {}), parity_obs=obs)
    out = tmp_path / "hil"
    code = main(
        [
            "hil",
            "--policy",
            str(tmp_path / "p.onnx"),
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
    ):
        assert key in r, key
    assert code == (0 if r["invariants_ok"] else 1)
    assert r["invariants_ok"]
    assert 0.3 < r["bus_load"] < 0.8  # 19 protected frames a cycle at 250 Hz on 1 Mbit/s
    log = (out / "bus-0.log").read_text().splitlines()
    assert log and all(line.startswith("(") for line in log)  # candump format
    assert any(" 080#" in line for line in log) and any(" 181#" in line for line in log)
    for png in ("clearance.png", "joints.png", "cycle_time.png", "bus_load.png"):
        assert (out / png).stat().st_size > 2000
    tel = np.load(out / "telemetry-0.npz")
    assert tel["q_rad"].shape[1] == 6 and len(tel["t_s"]) == r["per_episode"][0]["cycles"]


def test_realtime_mode_runs_on_the_wall_clock(tmp_path):
    # The physics on its own clock thread, the controller on a fixed-rate schedule: the run takes
    # about its duration in wall time and the report carries the realtime figures.
    import time

    torch.manual_seed(0)
    actor = Actor(LAYOUT.size, (32, 32))
    obs = np.random.default_rng(0).normal(size=(300, LAYOUT.size)).astype(np.float32)
    export_policy(actor, tmp_path / "p.onnx", metadata=policy_metadata({}, "per-ddpg", "paper", 0, {}), parity_obs=obs)
    out = tmp_path / "rt"
    args = ["hil", "--policy", str(tmp_path / "p.onnx"), "--scenario", "paper", "--duration-s", "1.0"]
    t0 = time.perf_counter()
    code = main([*args, "--mode", "realtime", "--out", str(out)])
    wall = time.perf_counter() - t0
    r = json.loads((out / "report.json").read_text())
    assert code == 0 and r["invariants_ok"] and r["mode"] == "realtime"
    cycles = r["per_episode"][0]["cycles"]
    assert 0 < cycles <= 250
    assert wall >= cycles * 0.004  # realtime: never faster than the clock
    assert set(r["period_jitter_us"]) == {"p50", "p99", "max"}
    assert r["deadline_misses"] == r["per_episode"][0]["overruns"]
