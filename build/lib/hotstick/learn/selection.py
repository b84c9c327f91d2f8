"""Which network a run ships: its snapshots over the last stretch of training, scored on validation
episodes that neither training, the periodic evaluations nor the held-out evaluation draw.

DDPG's deterministic policy moves between good and worse networks long after the learning curve
flattens: one paper run's last network reached 87.8 % of 400 held-out episodes where its
`best.pt`, chosen by 30 periodic-evaluation episodes, reached 82.0 %. Thirty episodes cannot tell
such networks apart (one episode is 3.3 points); a few hundred can. So every periodic checkpoint
keeps a small snapshot of the networks (`snapshots/step-NNNNNNN.pt`, no replay or optimizers), and
at the end of the run those of the last `select_window` of training, and the final network, are
each run on the same `select_episodes` validation episodes; the best (success minus collision
rate, ties to the later step) becomes policy.pt. `selection.csv` lists every candidate's figures.
"""

from __future__ import annotations

import csv
import io
import re
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

from hotstick.core.io import atomic_write_bytes, atomic_write_text

SNAPSHOTS = "snapshots"
_NAME = re.compile(r"step-(\d{7,})\.pt")


def snapshot_path(out: Path, step: int) -> Path:
    """Where the snapshot of the networks at `step` is kept."""
    return Path(out) / SNAPSHOTS / f"step-{step:07d}.pt"


def snapshots(out: Path) -> dict[int, Path]:
    """The run's snapshots by step (a file of another name in the folder is not one)."""
    folder = Path(out) / SNAPSHOTS
    found = {}
    for p in folder.glob("step-*.pt") if folder.is_dir() else ():
        m = _NAME.fullmatch(p.name)
        if m:
            found[int(m.group(1))] = p
    return dict(sorted(found.items()))


@dataclass(frozen=True)
class Candidate:
    step: int
    path: Path
    success_rate: float
    collision_rate: float
    incomplete_rate: float

    @property
    def score(self) -> float:
        """What is maximized: success minus collision rate, as for `best.pt`."""
        return self.success_rate - self.collision_rate


def candidates(out: Path, final: Path, final_step: int, window: float) -> dict[int, Path]:
    """The snapshots from step (1 - window) * final_step on, and the final network."""
    start = (1.0 - window) * final_step
    chosen = {s: p for s, p in snapshots(out).items() if start <= s < final_step}
    chosen[final_step] = Path(final)
    return chosen


def select_policy(
    out: Path,
    pool: dict[int, Path],
    evaluate: Callable[[Path], dict],
    progress: Callable[[dict], None] | None = None,
) -> Candidate:
    """Score every network of `pool` with `evaluate` (a summary of `learn.evaluate`), write
    selection.csv, copy the best to policy.pt and return it."""
    if not pool:
        raise ValueError("no network to select from")
    scored = []
    for k, (step, path) in enumerate(sorted(pool.items())):
        s = evaluate(path)
        scored.append(Candidate(step, Path(path), s["success_rate"], s["collision_rate"], s["incomplete_rate"]))
        if progress:
            progress({"selecting": k + 1, "of": len(pool), "candidate": scored[-1]})
    best = max(scored, key=lambda c: (c.score, c.step))
    text = io.StringIO()
    w = csv.writer(text)
    w.writerow(["step", "success_rate", "collision_rate", "incomplete_rate", "score", "chosen", "file"])
    for c in scored:
        w.writerow(
            [c.step, c.success_rate, c.collision_rate, c.incomplete_rate, f"{c.score:.4f}", int(c is best), c.path.name]
        )
    atomic_write_text(Path(out) / "selection.csv", text.getvalue())
    atomic_write_bytes(Path(out) / "policy.pt", best.path.read_bytes())
    return best
