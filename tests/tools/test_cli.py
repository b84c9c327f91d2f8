import json
import subprocess
import sys

import numpy as np
import pytest

from hotstick.core.scenario import load_scenario
from hotstick.tools.cli import main

GOOD = {
    "schema": "hotstick.scenario/1",
    "name": "one",
    "voltage_kv": 10.0,
    "conductors": [{"name": "B", "p0": [0.7, -1.5, 1.75], "p1": [0.7, 1.5, 1.75], "radius_m": 0.0095}],
    "obstacles": [],
    "episodes": [{"target_xyz": [0.7, 0.3, 1.75], "q0_rad": [0, -1.57, 1.57, -1.57, -1.57, 0]}],
}


def test_validate_good_and_bad(tmp_path, capsys):
    good = tmp_path / "good.json"
    good.write_text(json.dumps(GOOD))
    assert main(["scenarios", "validate", str(good)]) == 0
    assert "ok" in capsys.readouterr().out
    bad = tmp_path / "bad.json"
    bad.write_text(json.dumps({**GOOD, "voltage_kv": -3}))
    assert main(["scenarios", "validate", str(bad)]) == 2
    err = capsys.readouterr().err
    assert "voltage_kv" in err and "-3" in err


def test_bad_scenario_is_one_line_without_traceback(tmp_path):
    bad = tmp_path / "bad.json"
    bad.write_text(json.dumps({**GOOD, "conductors": [{**GOOD["conductors"][0], "radius_m": 0}]}))
    proc = subprocess.run(
        [
            sys.executable,
            "-m",
            "hotstick.tools.cli",
            "render",
            "--scenario",
            str(bad),
            "--out",
            str(tmp_path / "x.png"),
        ],
        capture_output=True,
        text=True,
    )
    assert proc.returncode == 2
    assert "Traceback" not in proc.stderr
    assert "conductors[0].radius_m" in proc.stderr


def test_generate_writes_a_valid_file(tmp_path, capsys):
    out = tmp_path / "gen.json"
    assert main(["scenarios", "generate", "--family", "paper", "--seed", "3", "--n", "5", "--out", str(out)]) == 0
    sc = load_scenario(out)
    assert len(sc.episodes) == 5 and sc.name == "paper-s3"


def test_render_png(tmp_path, capsys):
    out = tmp_path / "still.png"
    args = ["render", "--scenario", "paper", "--episode", "1", "--out", str(out), "--width", "96", "--height", "72"]
    assert main(args) == 0
    assert out.stat().st_size > 1000
    assert "wrote" in capsys.readouterr().out


def test_demo_runs_the_shipped_policy_through_the_hil_harness(tmp_path):
    # A short episode (1.5 s of simulated time): the shipped liveline policy over the virtual CAN bus,
    # then rendered.
    assert main(["demo", "--out", str(tmp_path), "--episodes", "1", "--duration-s", "1.5"]) == 0
    report = json.loads((tmp_path / "report.json").read_text())
    assert report["episodes"] == 1 and report["invariants_ok"]
    assert report["policy"].endswith("per-ddpg-liveline.onnx")
    assert report["per_episode"][0]["cycles"] > 0
    assert (tmp_path / "episode0.mp4").stat().st_size > 1000 and (tmp_path / "episode0.png").exists()
    assert (tmp_path / "bus-0.log").stat().st_size > 0  # every frame, candump format


def test_list_and_envelope(capsys):
    assert main(["scenarios", "list"]) == 0
    assert "liveline-10kv" in capsys.readouterr().out
    assert main(["scenarios", "envelope", "--family", "liveline"]) == 0
    assert json.loads(capsys.readouterr().out)["voltages_kv"] == [10.0, 20.0, 35.0]


def test_eval_takes_an_onnx_artifact_with_the_safety_layer_on(tmp_path):
    from hotstick.deploy.shipped import shipped_policy

    out = tmp_path / "eval.json"
    args = ["eval", "--policy", str(shipped_policy("paper")), "--scenarios", "paper", "--episodes", "2"]
    assert main([*args, "--safety", "on", "--seed", "5", "--json", str(out), "--quiet"]) == 0
    r = json.loads(out.read_text())
    assert r["episodes"] == 2 and r["safety"] and r["algo"] == "per-ddpg"
    assert r["collision_rate"] == 0.0  # with the layer in the loop nothing is touched or entered
    assert abs(r["success_rate"] + r["collision_rate"] + r["incomplete_rate"] - 1.0) < 1e-9
    # The task's reward, summed over the control steps the layer drove.
    assert np.isfinite(r["mean_return"]) and r["mean_return"] != 0.0
    # Through the layer too, each episode is counted under the phase it aimed at.
    args = ["eval", "--policy", str(shipped_policy("liveline")), "--scenarios", "liveline", "--episodes", "1"]
    assert main([*args, "--safety", "on", "--seed", "5", "--json", str(out), "--quiet"]) == 0
    phases = json.loads(out.read_text())["by_target_conductor"]
    assert sum(p["episodes"] for p in phases.values()) == 1 and set(phases) <= {"A", "B", "C"}


def test_eval_of_one_episode_runs_only_that_target_and_refuses_a_missing_one(tmp_path, capsys):
    from hotstick.deploy.shipped import shipped_policy

    out = tmp_path / "single.json"
    args = ["eval", "--policy", str(shipped_policy("paper")), "--scenarios", "paper", "--episodes", "3", "--quiet"]
    assert main([*args, "--episode", "0", "--json", str(out)]) == 0
    r = json.loads(out.read_text())
    assert r["episode"] == 0 and r["episodes"] == 3
    assert sorted(v["episodes"] for v in r["per_region"].values()) == [0, 0, 3]  # one target, one region
    assert main([*args, "--episode", "99"]) == 2
    assert "episode = 99" in capsys.readouterr().err


def test_bench_all_runs_every_bench_and_writes_the_named_keys(tmp_path, capsys):
    # The suite at a few iterations through the one command: each bench writes its JSON with the keys
    # its figures are quoted by and the machine's load (the figures themselves are not asserted
    # against each other: shared machines are noisy).
    assert main(["bench", "all", "--quick", "--json", str(tmp_path)]) == 0
    out = capsys.readouterr().out
    assert "torch eager / onnxruntime:" in out and "ours / SB3 (median):" in out
    keys = {
        "env": ("task_us_median", "bare_us_median"),
        "safety": ("layer_us_p99", "qp_us_p99"),
        "update": ("ours_ms_median", "sb3_td3_ms_median"),
        "policy": ("onnx_us_median", "torch_us_median"),
        "train": ("step_ms", "update_ms_median"),
        "replay": ("cases",),
    }
    steals = []
    for bench, names in keys.items():
        doc = json.loads((tmp_path / f"{bench}.json").read_text())
        assert doc["bench"] == bench
        for name in names:
            assert doc[name], (bench, name)
        m = doc["machine"]
        assert isinstance(m["idle"], bool) and len(m["load_average_start"]) == len(m["load_average_end"]) == 3
        # What the hypervisor took, beside what other processes used; unknown (None) for a bench over
        # within one tick of the kernel's CPU-time counters (10 ms), as a quick replay bench can be.
        assert m["cpu_steal"] is None or 0.0 <= m["cpu_steal"] <= 1.0
        steals.append(m["cpu_steal"])
    assert any(s is not None for s in steals)


def test_generate_and_eval_take_a_start_kind(tmp_path, capsys):
    from hotstick.deploy.shipped import shipped_policy
    from hotstick.safety.transfer import in_ready_envelope

    out = tmp_path / "stowed.json"
    args = ["scenarios", "generate", "--family", "paper", "--seed", "3", "--n", "2", "--start", "stowed"]
    assert main([*args, "--out", str(out)]) == 0
    sc = load_scenario(out)
    assert not any(in_ready_envelope(ep.q0_rad) for ep in sc.episodes)
    report = tmp_path / "eval.json"
    args = ["eval", "--policy", str(shipped_policy("paper")), "--scenarios", "paper", "--episodes", "2"]
    assert main([*args, "--start", "stowed", "--seed", "30000", "--quiet", "--json", str(report)]) == 0
    r = json.loads(report.read_text())
    assert r["start"] == "stowed" and r["episode_time_limit_s"] == 20.0
    assert sum(r["starts"].values()) == 2 and "in ready envelope" not in r["starts"]
    assert "stowed starts" in capsys.readouterr().out


def test_help_lists_train_and_train_help_names_config_and_resume(capsys):
    # `train` has its own parser (a config file under the flags); the top-level help still lists it.
    with pytest.raises(SystemExit):
        main(["--help"])
    assert "{train," in capsys.readouterr().out
    with pytest.raises(SystemExit):
        main(["train", "--help"])
    out = capsys.readouterr().out
    assert "--config FILE" in out and "--resume RUN" in out
