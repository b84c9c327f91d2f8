"""Two evaluation reports of the same episodes, compared episode by episode (`learn.compare`).

python tools/compare_evals.py A.json B.json
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from hotstick.learn.compare import compare


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("a", type=Path)
    ap.add_argument("b", type=Path)
    args = ap.parse_args(argv)
    try:
        c = compare(json.loads(args.a.read_text()), json.loads(args.b.read_text()))
    except (OSError, ValueError, KeyError) as exc:
        print(f"compare_evals: {exc}", file=sys.stderr)
        return 2
    print(f"A = {args.a}\nB = {args.b}\n{c['episodes']} paired episodes\n")
    print("| | A | B | only A | only B | McNemar exact p |")
    print("|---|---|---|---|---|---|")
    for what in ("success", "collision"):
        d = c[what]
        print(f"| {what} | {d['a']} | {d['b']} | {d['only_a']} | {d['only_b']} | {d['p']:.3g} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
