import json

from hotstick.tools.cli import main


def test_adversarial_episodes_through_the_layer_break_nothing(tmp_path, capsys):
    # The CI-sized run: 200 adversarial episodes of 0.3 s across both families, in two worker processes.
    out = tmp_path / "report.json"
    args = ["verify-safety", "--episodes", "200", "--duration-s", "0.3", "--seed", "3", "--json", str(out)]
    assert main([*args, "--workers", "2"]) == 0
    r = json.loads(out.read_text())
    for key in (
        "episodes",
        "clearance_violations",
        "collisions",
        "limit_violations",
        "min_clearance_m",
        "intervention_rate",
        "per_policy",
    ):
        assert key in r
    assert r["episodes"] == 200 and r["physics_steps"] == 200 * 150
    assert r["clearance_violations"] == r["collisions"] == r["limit_violations"] == 0
    assert set(r["per_policy"]) == {"random", "greedy", "ram", "limits", "chatter"}
    assert r["failure_rate_upper_95"] == 3 / 200
    assert all(v["episodes"] == 40 for v in r["per_policy"].values())
    assert len(list((tmp_path / "report.json.parts").glob("chunk-*.json"))) == 8
    # The figures of the run, from its chunks.
    from hotstick.tools.verify_figures import main as figures

    assert figures([str(tmp_path / "report.json.parts"), "--out", str(tmp_path / "fig")]) == 0
    for name in ("clearance", "compute"):
        assert (tmp_path / f"fig-{name}.png").stat().st_size > 5000
    assert "200 episodes in 8 chunks" in capsys.readouterr().out


def _counts(r: dict) -> dict:
    keys = ("episodes", "physics_steps", "clearance_violations", "collisions", "limit_violations", "interventions")
    return {k: r.get(k) for k in keys} | {"min": r["min_clearance_m"], "brakes": r["brakes"]}


def test_a_verification_resumes_and_extends_from_its_chunks(tmp_path):
    from hotstick.harness.verify import verify

    kw = dict(families=("paper", "liveline"), seed=5, duration_s=0.2, policy_path=None, chunk_size=2)
    parts = tmp_path / "r.json.parts"
    first = verify(3, parts_dir=parts, **kw)  # chunks 0 (2 episodes) and 1 (1 episode)
    assert sorted(p.name for p in parts.glob("chunk-*.json")) == ["chunk-00000.json", "chunk-00001.json"]
    seen = []
    extended = verify(5, parts_dir=parts, progress=lambda kind, done, total: seen.append((kind, done)), **kw)
    assert seen[0] == ("resumed", 2)  # chunk 0 reused; chunk 1 had too few episodes and ran again
    fresh = verify(5, parts_dir=tmp_path / "fresh.parts", **kw)
    assert _counts(extended) == _counts(fresh)
    assert extended["episodes"] == 5 and first["episodes"] == 3
    assert extended["physics_steps"] == 5 * 100


def test_chunks_of_a_different_verification_are_refused(tmp_path, capsys):
    out = tmp_path / "r.json"
    base = ["verify-safety", "--episodes", "1", "--duration-s", "0.1", "--json", str(out)]
    assert main([*base, "--seed", "1"]) == 0
    assert main([*base, "--seed", "2"]) == 2
    err = capsys.readouterr().err
    assert "different verification" in err and "seed 1 -> 2" in err


def test_chunks_computed_by_other_code_are_refused(tmp_path, capsys, monkeypatch):
    import hotstick.harness.verify as vs

    out = tmp_path / "r.json"
    args = ["verify-safety", "--episodes", "1", "--duration-s", "0.1", "--seed", "1", "--json", str(out)]
    assert main(args) == 0
    fingerprint = vs.code_fingerprint()
    assert json.loads(out.read_text())["code_sha256"] == fingerprint
    monkeypatch.setattr(vs, "code_fingerprint", lambda: "0" * 64)  # as if the layer had been edited since
    assert main(args) == 2
    assert "code_sha256" in capsys.readouterr().err


def test_the_policy_behind_the_layer_sees_the_setpoints_the_layer_sent():
    # As in the controller: the observation's command fields are the layer's last setpoint, not the
    # zeros of a task whose own step (which would set them) is never called.
    import numpy as np

    from hotstick.core.observation import SLICES
    from hotstick.core.robot import DQ_MAX_RAD_S
    from hotstick.harness.adversaries import LayerPerScene
    from hotstick.harness.verify import run_episode
    from hotstick.safety.layer import SafetyConfig
    from hotstick.sim.episodes import FixedEpisode, default_scenario
    from hotstick.sim.task import TaskConfig, make_env

    env = make_env(FixedEpisode(default_scenario("paper"), 0), TaskConfig(), seed=0)
    seen = []

    def policy(obs, k):
        seen.append(obs.copy())
        return 0.3 * DQ_MAX_RAD_S * np.array([1, -1, 1, -1, 1, -1])

    run_episode(env, LayerPerScene(SafetyConfig()), "trained", np.random.default_rng(0), 0.3, policy)
    assert len(seen) == 6
    cmd = np.array([o[SLICES["last_command_rad_s"]] for o in seen])
    acc = np.array([o[SLICES["setpoint_accel_rad_s2"]] for o in seen])
    assert not cmd[0].any() and not acc[0].any()  # at rest before the first command
    assert np.all(np.sign(cmd[2]) == [1, -1, 1, -1, 1, -1])  # then moving the way it was told
    assert np.abs(acc[1]).max() > 0.5


def test_killing_a_verification_ends_its_workers(tmp_path):
    # A parallel run's pool workers must not outlive it (before, a SIGKILL to the command left two
    # workers computing chunks for nobody on both cores).
    import os
    import signal
    import subprocess
    import sys
    import time
    from pathlib import Path

    def workers_of(pid: int) -> list[int]:
        out = []
        for d in Path("/proc").iterdir():
            if d.name.isdigit():
                try:
                    ppid = int((d / "stat").read_text().rsplit(")", 1)[1].split()[1])
                    cmd = (d / "cmdline").read_bytes()
                except (OSError, IndexError, ValueError):
                    continue
                if ppid == pid and b"spawn_main" in cmd and b"resource_tracker" not in cmd:
                    out.append(int(d.name))
        return out

    args = ["verify-safety", "--episodes", "400", "--duration-s", "0.5", "--workers", "2"]
    proc = subprocess.Popen([sys.executable, "-m", "hotstick.tools.cli", *args, "--json", str(tmp_path / "r.json")])
    try:
        deadline = time.monotonic() + 120
        while len(kids := workers_of(proc.pid)) < 2 and time.monotonic() < deadline:
            time.sleep(0.2)
        assert len(kids) == 2, "the pool did not start"
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait()
        deadline = time.monotonic() + 30
        alive = kids
        while alive and time.monotonic() < deadline:
            time.sleep(0.2)
            alive = [k for k in kids if Path(f"/proc/{k}").exists() and b"spawn_main" in _cmdline(k)]
        assert not alive, f"workers {alive} outlived the verification"
    finally:
        if proc.poll() is None:
            proc.kill()


def _cmdline(pid: int) -> bytes:
    try:
        with open(f"/proc/{pid}/cmdline", "rb") as f:
            return f.read()
    except OSError:
        return b""


def test_replay_reruns_one_episode_of_a_verification_exactly_with_its_trace(tmp_path, capsys):
    # Three episodes in one chunk, one per nominal policy: each policy's counts in the report are that
    # one episode's, so the replay of episode 2 (ram) must give the same counts, step for step.
    import csv

    out = tmp_path / "r.json"
    common = ["--duration-s", "0.2", "--seed", "11", "--scenarios", "liveline"]
    assert main(["verify-safety", "--episodes", "3", *common, "--json", str(out)]) == 0
    r = json.loads(out.read_text())
    assert r["failed_episodes"] == []
    trace = tmp_path / "trace.csv"
    assert main(["verify-safety", "--replay", "0:2", *common, "--trace", str(trace)]) == 0
    text = capsys.readouterr().out
    assert "chunk 0 episode 2: ram policy, liveline, 100 physics steps" in text
    rows = list(csv.DictReader(trace.open()))
    assert len(rows) == 100 == r["per_policy"]["ram"]["physics_steps"]
    closest = min(float(x["min_clearance_m"]) for x in rows)
    assert abs(closest - r["per_policy"]["ram"]["min_clearance_m"]) < 1e-12
    braked = any(x["braking"] == "1" for x in rows[-1:])
    assert braked == (r["per_policy"]["ram"]["brakes"] == 1)
    assert main(["verify-safety", "--replay", "zero", *common]) == 2
    assert main(["verify-safety", "--replay", "0:25", *common]) == 2
    assert "CHUNK:EPISODE" in capsys.readouterr().err
