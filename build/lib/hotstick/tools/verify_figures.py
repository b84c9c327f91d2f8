"""Figures of a verify-safety run from its chunk folder (`REPORT.parts/`), by `harness.verify_figures`.

    python tools/verify_figures.py runs/verify/report.json.parts --out docs/img/verify-10000

Writes `<out>-clearance.png` (per family and nominal policy, the distribution of the closest approach)
and `<out>-compute.png` (the layer's compute time per cycle over every cycle).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from hotstick.harness.verify_figures import write_figures


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("parts", type=Path, help="the REPORT.parts folder of a verify-safety run")
    ap.add_argument("--out", type=Path, required=True, help="path prefix of the PNGs")
    args = ap.parse_args(argv)
    try:
        lines = write_figures(args.parts, str(args.out))
    except ValueError as exc:
        print(f"verify_figures: {exc}", file=sys.stderr)
        return 2
    print("\n".join(lines))
    return 0


if __name__ == "__main__":
    sys.exit(main())
