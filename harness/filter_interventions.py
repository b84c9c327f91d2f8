"""How much the safety filter changed the commands of a HIL run's episodes, split by outcome: read
from the run's `report.json` and its per-cycle `telemetry-K.npz`."""

from __future__ import annotations

import json
from collections import Counter
from pathlib import Path

import numpy as np

from hotstick.safety.filter import FilterStatus


def filter_interventions(run_dir: Path, large_rad_s: float = 0.1) -> dict[str, dict]:
    """Per outcome ("succeeded", "failed"): episodes, cycles, |v - v_nom| percentiles, the share of
    cycles changed by more than `large_rad_s`, the nominal command's median size, and the filter's
    tightest rows over the changed cycles (share of those cycles, largest first)."""
    report = json.loads((run_dir / "report.json").read_text())
    groups: dict[str, dict[str, list]] = {}
    for ep in report["per_episode"]:
        tel = np.load(run_dir / f"telemetry-{ep['episode']}.npz")
        if "filter_change_rad_s" not in tel.files:
            raise ValueError(f"{run_dir}: telemetry without the filter's intervention (written by older code)")
        g = groups.setdefault("succeeded" if ep["success"] else "failed", {"change": [], "v_nom": [], "rows": []})
        g["change"].append(tel["filter_change_rad_s"])
        g["v_nom"].append(np.linalg.norm(tel["v_nom_rad_s"], axis=1))
        g["rows"].extend(tel["filter_active"][tel["filter_status"] == int(FilterStatus.MODIFIED)].tolist())
    out = {}
    for name, g in groups.items():
        change, rows = np.concatenate(g["change"]), Counter(g["rows"])
        out[name] = {
            "episodes": len(g["change"]),
            "cycles": int(change.size),
            "change_rad_s": {f"p{q}": float(np.nanpercentile(change, q)) for q in (50, 90, 99)},
            "changed_over_large": float(np.nanmean(change > large_rad_s)),
            "v_nom_rad_s_p50": float(np.median(np.concatenate(g["v_nom"]))),
            "tightest_rows": {k: v / max(1, sum(rows.values())) for k, v in rows.most_common()},
        }
    return out
