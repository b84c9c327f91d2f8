"""Evaluation: run a policy over fixed or freshly drawn episodes and count outcomes as the paper does.

Success, collision (a clearance violation counts as a collision) and incomplete rates, overall and
per region (1 middle, 2 right, 3 left), mean return and the closest approach, as a dict for JSON and
as the paper's tables in markdown; and for the collisions, what touched what and how soon.
"""

from __future__ import annotations

import bisect
import itertools
import re
from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from hotstick.core.observation import N_ARM
from hotstick.sim.episodes import EpisodeSource
from hotstick.sim.task import Outcome, TaskConfig, make_env

Policy = Callable[[np.ndarray], np.ndarray]
"""Raw observation (float32) -> normalized action in [-1, 1]."""


@dataclass(frozen=True)
class EpisodeRecord:
    outcome: Outcome
    region: int
    episode_return: float
    steps: int
    min_conductor_margin_m: float
    min_obstacle_m: float
    hit: str | None = None
    """For a collision: "robot part / what it touched" (`LiveLineReach.hit`), when known."""
    line_contact_steps: int = 0
    """Steps with the tool on its target conductor before the target (`LiveLineReach.line_contact_steps`)."""
    start_clearance_m: float = float("inf")
    """How near the start pose is to a hazard the policy can steer clear of (`sim.task.nearest_hazard_m`)."""
    scene: int = 0
    """Which scene of the run the episode played in, counted from 0 in order of first use (a family
    draws a new one every ten episodes; a scenario file is one scene)."""
    duration_s: float = float("nan")
    """Simulated time from the start to the episode's end (to the target, for a success)."""
    start: str = ""
    """How the stack started the episode (`safety.transfer.PlanStatus`: "in ready envelope", "ok"
    for a planned transfer, or why there was none); empty for a policy run alone."""
    stop: str = ""
    """Through the safety layer: the cause of a stop that ended the episode short of the target
    (`SafetyLayer.cause`), empty otherwise."""
    start_tool_clearance_m: float = float("inf")
    """How near the start pose holds the insulated tool to an obstacle, the ground or a conductor not
    its target (`start_tool_clearance_m`)."""
    target_conductor: str | None = None
    """The conductor the tool works on (`Episode.target_conductor`), None in a scene without one."""


def start_tool_clearance_m(task) -> float:
    """The tool's surface distance to the nearest obstacle, the ground or conductor other than its
    target at the episode's start pose, in the true scene (`LiveLineReach.true_clearances`); +inf for
    a scene without a tool. Kept beside the arm's `start_clearance_m`, which leaves the tool out."""
    if task.scenario.tool is None:
        return float("inf")
    return float(task.true_clearances(task.episode.q0_rad).obstacle_distance_m[N_ARM])


STEP_BINS = ((1, 10), (11, 30), (31, None))
"""Control steps into the episode at which collisions are counted (the early ones are start poses)."""
START_CLEARANCE_BINS_M = (0.0, 0.05, 0.1, 0.2)
"""Lower edges of the start-clearance bins of the report: half the paper family's start poses sit
within 0.1 m of a post or the ground, and most collisions come from those."""


def scene_number(scenes: list, scenario) -> int:
    """The episode's `EpisodeRecord.scene`: `scenes` holds the scene objects met so far, in order, and a
    scene is new when the task's scenario object changes."""
    if not scenes or scenes[-1] is not scenario:
        scenes.append(scenario)
    return len(scenes) - 1


def run_episodes(
    policy: Policy,
    source: EpisodeSource,
    n: int,
    config: TaskConfig | None,
    seed: int,
    progress: Callable[[int], None] | None = None,
    on_reset: Callable[[object], str] | None = None,
    position: dict | None = None,
) -> list[EpisodeRecord]:
    """`n` episodes of `policy` from `source`. `on_reset(task)`, when given, is called at each
    episode's start (a staged policy plans its transfer there) and returns how it started. With
    `position` (`LiveLineReach.stream_position`), the episodes are the seed's from there on."""
    env = make_env(source, config, seed=seed)
    if position is not None:
        env.task.seek(position)
    records = []
    scenes: list = []
    for k in range(n):
        ts = env.reset()
        tool_start_m = start_tool_clearance_m(env.task)  # before a staged start moves the arm
        start = on_reset(env.task) if on_reset is not None else ""
        scene = scene_number(scenes, env.task.scenario)
        ret, steps = 0.0, 0
        while not ts.last():
            ts = env.step(policy(ts.observation["observation"]))
            ret += ts.reward
            steps += 1
        task = env.task
        records.append(
            EpisodeRecord(
                Outcome(int(ts.observation["outcome"])),
                task.episode.region,
                ret,
                steps,
                float(task.min_margin_m),
                float(task.min_obstacle_m),
                " / ".join(task.hit) if task.hit else None,
                int(task.line_contact_steps),
                float(task.start_clearance_m),
                scene,
                steps * env.control_timestep(),
                start,
                start_tool_clearance_m=tool_start_m,
                target_conductor=task.episode.target_conductor,
            )
        )
        if progress:
            progress(k + 1)
    return records


def _rates(recs: list[EpisodeRecord]) -> dict[str, float | int]:
    n = len(recs)
    if n == 0:
        return {"episodes": 0, "success_rate": 0.0, "collision_rate": 0.0, "incomplete_rate": 0.0}
    out = [r.outcome for r in recs]
    return {
        "episodes": n,
        "success_rate": sum(o == Outcome.SUCCESS for o in out) / n,
        "collision_rate": sum(o in (Outcome.COLLISION, Outcome.CLEARANCE) for o in out) / n,
        "incomplete_rate": sum(o == Outcome.INCOMPLETE for o in out) / n,
    }


def summarize(recs: list[EpisodeRecord]) -> dict:
    """The JSON report: overall and per-region rates, mean return, closest approaches."""
    margins = [r.min_conductor_margin_m for r in recs if np.isfinite(r.min_conductor_margin_m)]
    summary = {
        **_rates(recs),
        "clearance_violation_rate": sum(r.outcome == Outcome.CLEARANCE for r in recs) / max(1, len(recs)),
        "per_region": {str(k): _rates([r for r in recs if r.region == k]) for k in (1, 2, 3)},
        "mean_return": float(np.mean([r.episode_return for r in recs])) if recs else 0.0,
        "std_return": float(np.std([r.episode_return for r in recs])) if recs else 0.0,
        "mean_steps": float(np.mean([r.steps for r in recs])) if recs else 0.0,
        # Closest approach of the conductive arm beyond the MAD (liveline), or to obstacles (paper).
        "min_clearance_m": float(min(margins)) if margins else float(min(r.min_obstacle_m for r in recs)),
        "min_obstacle_distance_m": float(min(r.min_obstacle_m for r in recs)) if recs else 0.0,
        "collisions": _collisions(recs),
        "by_start_clearance": _by_start_clearance(recs),
        "by_start_tool_clearance": _by_start_clearance(recs, "start_tool_clearance_m"),
        "by_target_conductor": _by_target_conductor(recs),
        "worst_scenes": _worst_scenes(recs),
        # One letter an episode, in order (s success, c collision, v clearance, i incomplete): with the
        # same --seed two reports meet the same episodes, so they compare episode by episode.
        "episode_outcomes": "".join(OUTCOME_LETTERS[r.outcome] for r in recs),
        # Allowed, but behind the safety layer a tool held by the line becomes a tracking stop.
        "line_contact_rate": sum(r.line_contact_steps > 0 for r in recs) / max(1, len(recs)),
        "time_to_target_s": _time_to_target(recs),
    }
    starts = Counter(r.start for r in recs if r.start)
    if starts:
        summary["starts"] = dict(starts.most_common())
    stopped = {k: r.stop for k, r in enumerate(recs) if r.stop}
    if stopped:
        summary["stops"] = dict(Counter(stop_kind(c) for c in stopped.values()).most_common())
        summary["stopped_episodes"] = {str(k): c for k, c in stopped.items()}
    return summary


def stop_kind(cause: str) -> str:
    """A stop's cause without its figures: "monitor: clearance ... (wrist_3 / conductor 1 ...)" and
    "tracking error 19 mm (budget 30 mm)" count with their kind."""
    kind = re.sub(r"[-+]?\d+(\.\d+)?", "#", cause)
    return re.sub(r" #+ mm at # s of a # s stop", "", kind)


def _time_to_target(recs: list[EpisodeRecord]) -> dict:
    """Median and 90th percentile of the simulated time to the target, over the successes."""
    t = [r.duration_s for r in recs if r.outcome == Outcome.SUCCESS and np.isfinite(r.duration_s)]
    if not t:
        return {}
    return {"p50": float(np.median(t)), "p90": float(np.percentile(t, 90)), "successes": len(t)}


def _collisions(recs: list[EpisodeRecord]) -> dict:
    """Collisions by contact pair (most frequent first) and by how soon they came."""
    hits = [r for r in recs if r.outcome in (Outcome.COLLISION, Outcome.CLEARANCE) and r.hit]
    by_step = {}
    for lo, hi in STEP_BINS:
        name = f"{lo}-{hi}" if hi else f"{lo}+"
        by_step[name] = sum(lo <= r.steps and (hi is None or r.steps <= hi) for r in hits)
    return {"by_contact": dict(Counter(r.hit for r in hits).most_common()), "by_step": by_step}


OUTCOME_LETTERS = {Outcome.SUCCESS: "s", Outcome.COLLISION: "c", Outcome.CLEARANCE: "v", Outcome.INCOMPLETE: "i"}
"""The letters of `episode_outcomes` in the report."""
WORST_SCENES = 5
"""Scenes listed in the report's `worst_scenes`: a few cluttered scenes can hold many of the failures."""


def _worst_scenes(recs: list[EpisodeRecord]) -> dict:
    """The scenes with the most failures (collisions first), and how many scenes the run met."""
    by_scene: dict[int, list[EpisodeRecord]] = {}
    for r in recs:
        by_scene.setdefault(r.scene, []).append(r)
    rated = [{"scene": i, **_rates(rs)} for i, rs in by_scene.items()]
    failed = [w for w in rated if w["success_rate"] < 1.0]
    failed.sort(key=lambda w: (-w["collision_rate"], w["success_rate"], w["scene"]))
    return {"scenes": len(by_scene), "worst": failed[:WORST_SCENES]}


def _by_target_conductor(recs: list[EpisodeRecord]) -> dict:
    """Rates by the conductor the tool works on, in name order (empty when no episode has one): a
    phase behind another is reached past it."""
    names = sorted({r.target_conductor for r in recs if r.target_conductor is not None})
    return {name: _rates([r for r in recs if r.target_conductor == name]) for name in names}


def _by_start_clearance(recs: list[EpisodeRecord], field: str = "start_clearance_m") -> dict:
    """Rates by how near the start pose is to a hazard, keyed "lo-hi" in metres (the last "lo+"), by
    the record's `field`: the arm's nearest hazard or the tool's (empty when no episode has one)."""
    gaps = [getattr(r, field) for r in recs]
    if recs and not any(np.isfinite(gaps)):
        return {}
    edges = START_CLEARANCE_BINS_M
    names = [f"{lo:g}-{hi:g}" for lo, hi in itertools.pairwise(edges)] + [f"{edges[-1]:g}+"]
    binned: list[list[EpisodeRecord]] = [[] for _ in names]
    for r, gap in zip(recs, gaps):  # by the upper edges: anything below the second edge lands in the first bin
        binned[bisect.bisect_right(edges[1:], gap)].append(r)
    return {name: _rates(b) for name, b in zip(names, binned)}


def markdown_table(summary: dict, title: str = "") -> str:
    """The paper's table layout: success / collision / incomplete %, overall and per region."""
    lines = [
        f"### {title}" if title else "",
        "",
        "| | episodes | success % | collision % | incomplete % |",
        "|---|---|---|---|---|",
    ]

    def row(name: str, s: dict) -> str:
        return (
            f"| {name} | {s['episodes']} | {100 * s['success_rate']:.2f} | {100 * s['collision_rate']:.2f} | "
            f"{100 * s['incomplete_rate']:.2f} |"
        )

    lines.append(row("all", summary))
    names = {"1": "region 1 (middle)", "2": "region 2 (right)", "3": "region 3 (left)"}
    for k, s in summary["per_region"].items():
        lines.append(row(names[k], s))
    lines += [
        "",
        f"mean return {summary['mean_return']:.2f} ± {summary['std_return']:.2f}; "
        f"closest approach {summary['min_clearance_m']:+.3f} m",
    ]
    hits = summary.get("collisions", {})
    if hits.get("by_contact"):
        top = ", ".join(f"{pair} {n}" for pair, n in list(hits["by_contact"].items())[:5])
        steps = ", ".join(f"{name}: {n}" for name, n in hits["by_step"].items())
        lines.append(f"collisions by contact: {top}; by step: {steps}")
    for key, label in (
        ("by_start_clearance", "by start clearance"),
        ("by_start_tool_clearance", "by the tool's start clearance"),
    ):
        starts = summary.get(key, {})
        if starts:
            parts = [
                f"{name} m: {s['episodes']} episodes, {100 * s['collision_rate']:.1f} % collision"
                for name, s in starts.items()
                if s["episodes"]
            ]
            lines.append(f"{label}: " + "; ".join(parts))
    phases = summary.get("by_target_conductor", {})
    if phases:
        parts = [
            f"{name}: {s['episodes']} episodes, {100 * s['success_rate']:.1f} % success, "
            f"{100 * s['collision_rate']:.1f} % collision"
            for name, s in phases.items()
        ]
        lines.append("by target conductor: " + "; ".join(parts))
    scenes = summary.get("worst_scenes", {})
    if scenes.get("scenes", 0) > 1 and scenes["worst"]:
        parts = [
            f"#{w['scene']} {round(w['collision_rate'] * w['episodes'])} collided, "
            f"{round(w['incomplete_rate'] * w['episodes'])} incomplete of {w['episodes']}"
            for w in scenes["worst"]
        ]
        lines.append(f"worst scenes (of {scenes['scenes']}): " + "; ".join(parts))
    t = summary.get("time_to_target_s") or {}
    if t:
        lines.append(f"time to target (successes): median {t['p50']:.2f} s, p90 {t['p90']:.2f} s")
    if summary.get("starts"):
        lines.append("starts: " + ", ".join(f"{k} {v}" for k, v in summary["starts"].items()))
    if summary.get("stops"):
        lines.append("stopped by the safety layer: " + "; ".join(f"{k} {v}" for k, v in summary["stops"].items()))
    if summary.get("line_contact_rate"):
        lines.append(
            f"tool on its target conductor before the target in {100 * summary['line_contact_rate']:.1f} % of episodes"
        )
    return "\n".join(lines).strip() + "\n"
