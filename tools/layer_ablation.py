"""python tools/layer_ablation.py --policy P --scenarios FAMILY --episodes N --seed S [--json R]: the
same episodes alone and through the safety layer's command path one part at a time (smoother,
acceleration limit, filter, whole layer), each compared episode by episode with alone."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from hotstick.core.io import atomic_write_text
from hotstick.harness.layer_ablation import PARTS, layer_ablation, safety_config


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--policy", type=Path, required=True, help="an exported .onnx policy or a checkpoint")
    ap.add_argument("--scenarios", default="liveline", help="a family, independent:FAMILY or a scenario file")
    ap.add_argument("--episodes", type=int, default=200, help="episodes per part")
    ap.add_argument("--seed", type=int, default=30000, help="the episodes' seed (as hotstick eval --seed)")
    ap.add_argument("--parts", nargs="+", default=list(PARTS), choices=PARTS, help="parts to run, in order")
    ap.add_argument(
        "--set",
        action="append",
        default=[],
        metavar="FIELD=VALUE",
        help="a safety.config.SafetyConfig field for every part, e.g. barrier_rate_per_s=3 (repeatable)",
    )
    ap.add_argument("--json", type=Path, help="write the report here")
    args = ap.parse_args(argv)
    try:
        config = safety_config(args.set)
    except ValueError as exc:
        ap.error(str(exc))

    def progress(part: str, k: int) -> None:
        if k % 25 == 0 or k == args.episodes:
            print(f"  {part}: {k}/{args.episodes}", flush=True)

    r = layer_ablation(args.policy, args.scenarios, args.episodes, args.seed, tuple(args.parts), progress, config)
    a = r["alone"]
    print(f"{r['policy']} on {r['scenarios']}, {r['episodes']} episodes, seed {r['seed']} ({r['code_version']})")
    print(f"  {'':<20} success  collision  incomplete   lost  gained  p (success)")

    def rates(p: dict) -> str:
        s, c, i = (100 * p[k] for k in ("success_rate", "collision_rate", "incomplete_rate"))
        return f"{s:6.1f} %  {c:7.1f} %  {i:8.1f} %"

    print(f"  {'alone':<20} {rates(a)}")
    for part, p in r["parts"].items():
        c = p["against_alone"]["success"]
        stops = f"   stops: {', '.join(p['stops'])}" if p["stops"] else ""
        print(f"  {part:<20} {rates(p)}  {c['only_a']:5d}  {c['only_b']:6d}  {c['p']:.3g}{stops}")
    if args.json:
        atomic_write_text(args.json, json.dumps(r, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
