import csv
import dataclasses
from pathlib import Path

import pytest

from hotstick.learn.checkpoint import load_checkpoint
from hotstick.learn.selection import candidates, select_policy, snapshot_path, snapshots
from hotstick.learn.train import train
from tests.learn.test_train import _cfg


def _files(tmp_path: Path, steps: list[int]) -> dict[int, Path]:
    out = {}
    for s in steps:
        p = snapshot_path(tmp_path, s)
        p.parent.mkdir(parents=True, exist_ok=True)
        p.write_bytes(f"net {s}".encode())
        out[s] = p
    return out


def test_candidates_are_the_last_window_of_snapshots_and_the_final_network(tmp_path):
    _files(tmp_path, [100, 200, 300, 400])
    (tmp_path / "snapshots" / "notes.pt").write_text("not a snapshot")
    assert list(snapshots(tmp_path)) == [100, 200, 300, 400]
    final = tmp_path / "final.pt"
    pool = candidates(tmp_path, final, 410, 0.5)
    assert pool == {300: snapshot_path(tmp_path, 300), 400: snapshot_path(tmp_path, 400), 410: final}
    assert list(candidates(tmp_path, final, 410, 1.0)) == [100, 200, 300, 400, 410]


def test_the_best_score_is_shipped_ties_to_the_later_step(tmp_path):
    pool = _files(tmp_path, [100, 200, 300])
    figures = {  # success, collision: scores 0.6, 0.8, 0.8
        100: (0.7, 0.1),
        200: (0.85, 0.05),
        300: (0.9, 0.1),
    }

    def evaluate(path: Path) -> dict:
        s, c = figures[int(path.read_bytes().split()[1])]
        return {"success_rate": s, "collision_rate": c, "incomplete_rate": 1 - s - c}

    seen = []
    best = select_policy(tmp_path, pool, evaluate, seen.append)
    assert best.step == 300 and best.score == pytest.approx(0.8)
    assert (tmp_path / "policy.pt").read_bytes() == b"net 300"
    assert [d["selecting"] for d in seen] == [1, 2, 3] and seen[-1]["of"] == 3
    with (tmp_path / "selection.csv").open() as f:
        rows = list(csv.DictReader(f))
    assert [int(r["step"]) for r in rows] == [100, 200, 300]
    assert [r["chosen"] for r in rows] == ["0", "0", "1"]
    with pytest.raises(ValueError, match="no network"):
        select_policy(tmp_path, {}, evaluate)


def test_a_run_with_selection_ships_its_best_validated_snapshot(tmp_path):
    cfg = _cfg(tmp_path, total_steps=600, checkpoint_every_steps=100, select_episodes=3, select_window=0.6)
    seen = []
    out = train(cfg, progress=seen.append)
    steps = list(snapshots(out))
    assert len(steps) >= 4 and all(not load_checkpoint(snapshot_path(out, s))["replay"] for s in steps)
    with (out / "selection.csv").open() as f:
        rows = list(csv.DictReader(f))
    # The snapshots from step 240 on and the final network, each scored on the same 3 episodes.
    assert [int(r["step"]) for r in rows] == [s for s in steps if s >= 240] + [600]
    chosen = [r for r in rows if r["chosen"] == "1"]
    assert len(chosen) == 1 and float(chosen[0]["score"]) == max(float(r["score"]) for r in rows)
    source = out / "final.pt" if chosen[0]["file"] == "final.pt" else out / "snapshots" / chosen[0]["file"]
    assert (out / "policy.pt").read_bytes() == source.read_bytes()
    assert seen[-1]["selected"].step == int(chosen[0]["step"])  # what the CLI reports

    # Without selection the same folder ships the last network, and the old table goes.
    out = train(dataclasses.replace(cfg, select_episodes=0))
    assert (out / "policy.pt").read_bytes() == (out / "final.pt").read_bytes()
    assert not (out / "selection.csv").exists()
