"""A training run's folder: its recorded config (config.json) and its logs, written so that a kill
loses nothing already written.

    config.json    the resolved config, the code version the run started at and (`resumed_at`) the one
                   of each resume, the torch version and the observation layout
    progress.csv   one row per training episode: step, return, outcome, region, length, wall time
    eval.csv       one row per periodic evaluation
    tb/            TensorBoard events (losses, returns, success rate)
"""

from __future__ import annotations

import csv
import json
import subprocess
from pathlib import Path

import torch

from hotstick.core.io import atomic_write_text
from hotstick.core.observation import LAYOUT
from hotstick.learn.config import TrainConfig, to_jsonable

PROGRESS_COLUMNS = ("episode", "step", "return", "outcome", "region", "length", "wall_s", "demo")
EVAL_COLUMNS = (
    "episode",
    "step",
    "success_rate",
    "collision_rate",
    "incomplete_rate",
    "mean_return",
    "min_clearance_m",
    "wall_s",
)


def remove_stale_temporaries(out: Path) -> list[Path]:
    """Remove what a killed run's atomic writes left in `out` (`core.io.atomic_writer` writes into
    `.NAME.XXXX.tmp` beside NAME and renames it over NAME when whole; a kill in between leaves the
    temporary). Only for a run folder nothing else is writing to: a resumed run owns it."""
    stale = sorted(Path(out).rglob(".*.tmp"))  # the snapshots' folder too
    for path in stale:
        path.unlink(missing_ok=True)
    return stale


def code_version() -> str:
    """The repository's commit (short), `-dirty` with uncommitted changes; "unknown" outside git."""
    try:
        root = Path(__file__).resolve().parents[1]
        rev = subprocess.run(
            ["git", "-C", str(root), "rev-parse", "--short", "HEAD"], capture_output=True, text=True, timeout=5
        )
        dirty = subprocess.run(
            ["git", "-C", str(root), "status", "--porcelain", "--untracked-files=no"],
            capture_output=True,
            text=True,
            timeout=5,
        )
        return rev.stdout.strip() + ("-dirty" if dirty.stdout.strip() else "") if rev.returncode == 0 else "unknown"
    except (OSError, subprocess.SubprocessError):
        return "unknown"


def recorded_meta(out: Path) -> dict:
    """The run folder's config.json as written, or {} when it is missing or unreadable."""
    try:
        meta = json.loads((out / "config.json").read_text())
    except (OSError, ValueError):
        return {}
    return meta if isinstance(meta, dict) else {}


def write_run_config(out: Path, cfg: TrainConfig, resume: bool, extended_from: int | None) -> None:
    """config.json. On resume the commit the run started at stays its code version and each resume
    adds the one it ran on; `extended_from` is the step budget a `--total-steps` extension replaced."""
    meta = {
        "config": to_jsonable(cfg),
        "code_version": code_version(),
        "torch": torch.__version__,
        "observation_layout": LAYOUT.to_dict(),
    }
    if resume:
        earlier = recorded_meta(out)
        if "code_version" in earlier:
            meta["code_version"] = earlier["code_version"]
        meta["resumed_at"] = [*earlier.get("resumed_at", []), code_version()]
        budgets = [*earlier.get("extended_from", []), *([extended_from] if extended_from is not None else [])]
        if budgets:  # the budgets it ran under before this one, oldest first
            meta["extended_from"] = budgets
    atomic_write_text(out / "config.json", json.dumps(meta, indent=1))


class RunLogs:
    """progress.csv and eval.csv appended row by row (flushed, so a kill loses nothing written) and
    TensorBoard."""

    def __init__(self, out: Path, resume: bool, episodes_done: int = 0) -> None:
        """On resume the rows of episodes after the checkpoint's (`episodes_done`), which the killed
        run wrote and the resumed one runs again, are dropped first."""
        from torch.utils.tensorboard import SummaryWriter

        self.tb = SummaryWriter(str(out / "tb"))
        self._files = {}
        self._writers = {}
        for name, cols in (("progress", PROGRESS_COLUMNS), ("eval", EVAL_COLUMNS)):
            path = out / f"{name}.csv"
            lines = path.read_text().splitlines(keepends=True) if resume and path.exists() else []
            new = not lines  # (a header is flushed with the first row: a kill before it leaves nothing)
            if not new:
                # A whole row (a kill can cut the last one) of an episode the checkpoint holds.
                kept = [lines[0]] + [
                    ln for ln in lines[1:] if ln.endswith("\n") and int(ln.split(",", 1)[0]) <= episodes_done
                ]
                if len(kept) < len(lines):
                    atomic_write_text(path, "".join(kept))
            f = path.open("w" if new else "a", newline="")
            w = csv.writer(f)
            if new:
                w.writerow(cols)
            self._files[name], self._writers[name] = f, w

    def row(self, name: str, values: list) -> None:
        self._writers[name].writerow(values)
        self._files[name].flush()

    def close(self) -> None:
        for f in self._files.values():
            f.close()
        self.tb.close()
