"""python tools/filter_interventions.py RUN_DIR...: how much the safety filter changed each HIL run's
commands, for the episodes that reached the target and those that did not."""

from __future__ import annotations

import argparse
from pathlib import Path

from hotstick.harness.filter_interventions import filter_interventions


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("runs", nargs="+", type=Path, help="hotstick hil --out folders")
    args = ap.parse_args(argv)
    for run in args.runs:
        print(run)
        for outcome, g in filter_interventions(run).items():
            c = g["change_rad_s"]
            print(
                f"  {outcome}: {g['episodes']} episodes, {g['cycles']} cycles; |v - v_nom| p50 {c['p50']:.3f}, "
                f"p90 {c['p90']:.3f}, p99 {c['p99']:.3f} rad/s; over 0.1 rad/s in "
                f"{100 * g['changed_over_large']:.1f} % of cycles; |v_nom| p50 {g['v_nom_rad_s_p50']:.2f} rad/s"
            )
            rows = ", ".join(f"{k} {100 * v:.1f} %" for k, v in list(g["tightest_rows"].items())[:4])
            print(f"    tightest row of the changed cycles: {rows}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
