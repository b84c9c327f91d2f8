"""`hotstick verify-safety`: progress, the summary and `--replay`'s account, around `harness.verify`."""

from __future__ import annotations

import csv
import io
import json
import sys
import time
from pathlib import Path

from hotstick.core.io import atomic_write_text
from hotstick.harness.backend import Backend
from hotstick.harness.verify import TRACE_COLUMNS, replay, verify


def verify_main(
    episodes: int,
    families: tuple[str, ...],
    seed: int,
    duration_s: float,
    policy: Path | None,
    json_out: Path | None,
    starts: tuple[str, ...] = ("ready",),
    backend: Backend | None = None,
) -> int:
    t0 = time.time()
    start: list[int] = []

    def progress(kind: str, done: int, total: int) -> None:
        if kind == "resumed":
            start.append(done)
            print(f"  resuming: {done}/{total} episodes already verified", file=sys.stderr, flush=True)
            return
        new = done - (start[0] if start else 0)
        eta = (time.time() - t0) / max(1, new) * (total - done)
        print(
            f"  {done}/{total} episodes ({time.time() - t0:.0f} s, about {eta / 60:.0f} min left)",
            file=sys.stderr,
            flush=True,
        )

    parts = json_out.with_name(json_out.name + ".parts") if json_out else None
    try:
        r = verify(
            episodes, families, seed, duration_s, policy, progress, parts_dir=parts, starts=starts, backend=backend
        )
    except ValueError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    if json_out:
        atomic_write_text(json_out, json.dumps(r, indent=1))
    print(
        f"{r['episodes']} episodes, {r['physics_steps']:,} physics steps: clearance violations "
        f"{r['clearance_violations']}, collisions {r['collisions']}, limit violations {r['limit_violations']}"
    )
    cc = r["cycle_compute_us"]
    print(
        f"min clearance {r['min_clearance_m']:+.3f} m; intervention rate {r['intervention_rate']:.3f}; "
        f"cycle compute p50 {cc.get('p50', 0):.0f} us, p99 {cc.get('p99', 0):.0f} us"
    )
    for k, v in r["per_policy"].items():
        print(
            f"  {k:<8} episodes {v['episodes']:>5}  clearance {v['clearance_violations']:>4}  collisions "
            f"{v['collisions']:>4}  limits {v['limit_violations']:>4}  min clearance "
            f"{(v['min_clearance_m'] if v['min_clearance_m'] is not None else float('nan')):+.3f} m"
        )
    if len(r["per_start"]) > 1:
        for k, v in r["per_start"].items():
            print(
                f"  from {k:<7} episodes {v['episodes']:>5}  clearance {v['clearance_violations']:>4}  collisions "
                f"{v['collisions']:>4}  limits {v['limit_violations']:>4}"
            )
    if r["failure_rate_upper_95"] is not None:
        print(
            f"no failure: per-episode failure probability below {r['failure_rate_upper_95']:.2e} (95 %, rule of three)"
        )
    print(
        f"largest tracking error {1000 * r['max_tracking_error_m']:.1f} mm (budget "
        f"{1000 * r['config']['tracking_error_m']:.0f} mm, exceeded on {r['tracking_exceeded']} steps); "
        f"monitor backups {r['backups']} cycles; brakes {r['brakes']}: "
        + ", ".join(f"{k} {v}" for k, v in r["brake_causes"].items())
    )
    for f in r["failed_episodes"]:
        print(
            f"  failed: --replay {f['replay']} ({f['policy']}, {f['family']}): clearance {f['clearance_violations']}, "
            f"collisions {f['collisions']}, limits {f['limit_violations']}, tracking {f['tracking_exceeded']} steps"
        )
    failures = r["clearance_violations"] + r["collisions"] + r["limit_violations"] + r["tracking_exceeded"]
    return 0 if failures == 0 else 1


def replay_main(
    spec: str,
    families: tuple[str, ...],
    seed: int,
    duration_s: float,
    policy: Path | None,
    trace_out: Path | None,
    starts: tuple[str, ...] = ("ready",),
) -> int:
    """`verify-safety --replay CHUNK:EPISODE [--trace out.csv]`: one episode of a verification again,
    with the same families, seed, duration and policy, and its trace per physics step."""
    try:
        chunk, episode = (int(x) for x in spec.split(":"))
    except ValueError:
        print(
            f"error: --replay takes CHUNK:EPISODE (as a report's failed_episodes lists), not {spec!r}", file=sys.stderr
        )
        return 2
    try:
        kind, c, trace = replay(chunk, episode, families, seed, duration_s, policy, starts=starts)
    except ValueError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    if trace_out:
        buf = io.StringIO()
        w = csv.writer(buf)
        w.writerow(TRACE_COLUMNS)
        w.writerows(trace)
        atomic_write_text(trace_out, buf.getvalue())
    col = {k: i for i, k in enumerate(TRACE_COLUMNS)}

    def first(name: str) -> str:
        hits = [row[col["t_s"]] for row in trace if row[col[name]]]
        return f"{len(hits)} steps, first at t={hits[0]:.3f} s" if hits else "none"

    print(
        f"chunk {chunk} episode {episode}: {kind} policy, {families[chunk % len(families)]}, {len(trace)} physics steps"
    )
    for name in ("clearance_violation", "collision", "limit_violation", "contacts"):
        print(f"  {name.replace('_', ' ')}: {first(name)}")
    print(
        f"  largest tracking error {1000 * c.max_tracking_error_m:.1f} mm (exceeded on {c.tracking_exceeded} steps); "
        f"closest {c.min_clearance_m:+.3f} m; "
        + (f"braked: {next(row[col['cause']] for row in trace if row[col['braking']])}" if c.brakes else "no brake")
    )
    if trace_out:
        print(f"  trace: {trace_out} ({', '.join(TRACE_COLUMNS)})")
    failures = c.clearance_violations + c.collisions + c.limit_violations + c.tracking_exceeded
    return 0 if failures == 0 else 1
