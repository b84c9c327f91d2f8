"""Record the safety filter's hardest cycles as regression cases (npz) for tests/safety
(`harness.safety_cases`).

    python tools/record_safety_cases.py --out tests/safety/cases.npz [--episodes 24] [--seed 11]
"""

from __future__ import annotations

import argparse
import io
import sys
from pathlib import Path

import numpy as np

from hotstick.core.io import atomic_write_bytes
from hotstick.harness.safety_cases import record


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, required=True)
    ap.add_argument("--episodes", type=int, default=24)
    ap.add_argument("--seed", type=int, default=11)
    ap.add_argument("--seconds", type=float, default=2.0)
    args = ap.parse_args(argv)
    cases = record(args.episodes, args.seed, args.seconds)
    buf = io.BytesIO()
    np.savez_compressed(buf, **cases)
    atomic_write_bytes(args.out, buf.getvalue())
    print(f"wrote {args.out}: {len(cases['q'])} cases from {len(cases['scenarios'])} episodes")
    return 0


if __name__ == "__main__":
    sys.exit(main())
