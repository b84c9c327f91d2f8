import json

from tools.cli import main


def test_a_tiny_sweep_trains_evaluates_and_tabulates(tmp_path):
    out = tmp_path / "sweep"
    args = [
        "sweep",
        "--out",
        str(out),
        "--algos",
        "per-ddpg",
        "ddpg",
        "--seeds",
        "1",
        "--total-steps",
        "300",
        "--eval-episodes",
        "2",
    ]
    assert main(args) == 0
    report = json.loads((out / "sweep.json").read_text())
    assert set(report["algos"]) == {"per-ddpg", "ddpg"}
    assert len(report["algos"]["ddpg"]["success_rate"]) == 1
    md = (out / "sweep.md").read_text()
    assert "| per-ddpg |" in md and "| ddpg |" in md
    assert (out / "reward.png").stat().st_size > 5000 and (out / "success.png").exists()
    # Resumable: a second call finds every run done and only rebuilds the tables.
    assert main(args) == 0


def test_a_single_target_sweep_is_evaluated_on_its_training_target(tmp_path):
    out = tmp_path / "sweep"
    args = ["sweep", "--out", str(out), "--algos", "ddpg", "--seeds", "1", "--mode", "single"]
    assert main([*args, "--total-steps", "300", "--eval-episodes", "2"]) == 0
    ev = json.loads((out / "paper-single-ddpg-s1" / "eval-paper-single-2.json").read_text())
    assert ev["episode"] == 0 and ev["episodes"] == 2
    assert "on the training target" in (out / "sweep.md").read_text()
