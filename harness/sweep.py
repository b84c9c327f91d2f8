"""`hotstick sweep`: algorithms x seeds as parallel training runs, then evaluation and the tables.
The runs are processes here or Ray tasks on a local instance or a cluster (`harness.sweep_jobs`).

Resumable: a run with a policy.pt is done and skipped, a run with only a checkpoint is resumed; an
evaluation JSON of the sweep's evaluation seed is kept, any other is done again. A run folder with
only a policy.pt and its evaluation (a shipped policy trained elsewhere) enters the tables, not the
curves or the convergence column. Each process writes its own log (RUN.log). The tables give
mean +- std across seeds; the curves are the paper's figures 5 and 6 (reward and success against
episodes, shaded spread).
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np

from hotstick.core.io import atomic_write_text
from hotstick.harness.backend import Backend
from hotstick.harness.sweep_jobs import Job, run_jobs


def _eval_name(family: str, mode: str, episodes: int) -> str:
    return f"eval-{family}{'-single' if mode == 'single' else ''}-{episodes}.json"


def _evaluated_with(js: Path, eval_seed: int) -> bool:
    """The evaluation JSON is there and drew its episodes with this seed (else it is done again)."""
    return js.exists() and json.loads(js.read_text()).get("seed") == eval_seed


def _mean_std(values: list[float]) -> str:
    a = np.asarray(values, float)
    return f"{a.mean():.2f} ± {a.std():.2f}" if a.size else "n/a"


def sweep(
    algos: list[str],
    seeds: list[int],
    family: str,
    mode: str,
    out: Path,
    parallel: int,
    train_args: list[str],
    eval_episodes: int,
    eval_seed: int,
    backend: Backend | None = None,
) -> int:
    """Train, evaluate, tabulate; 1 when a run failed (the others are tabulated), else 0."""
    from hotstick.learn.curves import episodes_to_converge, plot_curves, read_progress

    backend = backend or Backend()
    out.mkdir(parents=True, exist_ok=True)
    train_jobs, runs = [], {}
    for algo in algos:
        for seed in seeds:
            name = f"{family}-{mode}-{algo}-s{seed}"
            runs.setdefault(algo, []).append(out / name)
            if (out / name / "policy.pt").exists():
                continue
            if (out / name / "checkpoint.pt").exists():
                args = ["train", "--resume", name]
            else:
                args = ["train", "--algo", algo, "--family", family, "--mode", mode, "--seed", str(seed), "--out", name]
                args += train_args
            train_jobs.append(Job(tuple(args), name, f"{name}.log", sends=(name,), returns=(name,)))
    failed = run_jobs(train_jobs, out, backend, "train", parallel)

    eval_jobs = []
    for algo_runs in runs.values():
        for run in algo_runs:
            js = f"{run.name}/{_eval_name(family, mode, eval_episodes)}"
            if run.name in failed or _evaluated_with(out / js, eval_seed):
                continue
            args = ["eval", "--policy", f"{run.name}/policy.pt", "--scenarios", family]
            args += ["--episodes", str(eval_episodes), "--seed", str(eval_seed), "--json", js, "--quiet"]
            # Single-target runs are judged on their own target (train's FixedEpisode).
            args += ["--episode", "0"] if mode == "single" else []
            eval_jobs.append(Job(tuple(args), run.name, f"{run.name}.eval.log", (f"{run.name}/policy.pt",), (js,)))
    failed += run_jobs(eval_jobs, out, backend, "eval", parallel)
    if failed:
        print(f"failed: {', '.join(failed)} (see their logs); the tables leave them out", file=sys.stderr)
        runs = {a: [r for r in rs if r.name not in failed] for a, rs in runs.items()}
        runs = {a: rs for a, rs in runs.items() if rs}
        if not runs:
            return 1

    report: dict = {
        "family": family,
        "mode": mode,
        "seeds": seeds,
        "eval_episodes": eval_episodes,
        "eval_seed": eval_seed,
        "algos": {},
    }
    lines = [
        f"## {family}, {mode} targets: {len(seeds)} seed{'' if len(seeds) == 1 else 's'}, "
        f"{eval_episodes} evaluation episodes (seed {eval_seed}"
        + (", on the training target)" if mode == "single" else ")"),
        "",
        "| algorithm | success % | collision % | incomplete % | mean return | episodes to converge |",
        "|---|---|---|---|---|---|",
    ]
    for algo, algo_runs in runs.items():
        evals = [json.loads((r / _eval_name(family, mode, eval_episodes)).read_text()) for r in algo_runs]
        logged = [r for r in algo_runs if (r / "progress.csv").exists()]  # not a policy entered without its log
        conv = [episodes_to_converge(read_progress(r)["success"]) for r in logged]
        entry = {k: [e[k] for e in evals] for k in ("success_rate", "collision_rate", "incomplete_rate", "mean_return")}
        entry["per_region"] = {
            k: {
                m: [e["per_region"][k][m] for e in evals] for m in ("success_rate", "collision_rate", "incomplete_rate")
            }
            for k in ("1", "2", "3")
        }
        entry["episodes_to_converge"] = conv
        report["algos"][algo] = entry
        conv_ok = [c for c in conv if c is not None]
        conv_txt = (
            _mean_std(conv_ok)
            if len(conv_ok) == len(conv)
            else f"{_mean_std(conv_ok)} ({len(conv) - len(conv_ok)} of {len(conv)} never)"
        ) + (f" ({len(conv)} of {len(algo_runs)} runs logged)" if len(logged) < len(algo_runs) else "")
        lines.append(
            f"| {algo} | {_mean_std([100 * v for v in entry['success_rate']])} | "
            f"{_mean_std([100 * v for v in entry['collision_rate']])} | "
            f"{_mean_std([100 * v for v in entry['incomplete_rate']])} | {_mean_std(entry['mean_return'])} | "
            f"{conv_txt} |"
        )
    lines += [
        "",
        "Per region (success / collision / incomplete %, mean over seeds):",
        "",
        "| algorithm | region 1 (middle) | region 2 (right) | region 3 (left) |",
        "|---|---|---|---|",
    ]
    for algo, e in report["algos"].items():
        cells = []
        for k in ("1", "2", "3"):
            r = e["per_region"][k]
            cells.append(
                " / ".join(f"{100 * np.mean(r[m]):.2f}" for m in ("success_rate", "collision_rate", "incomplete_rate"))
            )
        lines.append(f"| {algo} | " + " | ".join(cells) + " |")
    plot_curves(runs, "return", out / "reward.png")
    plot_curves(runs, "success", out / "success.png")
    # The algorithms' episodes differ in length, so the same step budget is a different episode count.
    plot_curves(runs, "success", out / "success-by-step.png", against="step")
    lines += ["", "![reward](reward.png) ![success](success.png) ![success by step](success-by-step.png)", ""]
    atomic_write_text(out / "sweep.md", "\n".join(lines))
    atomic_write_text(out / "sweep.json", json.dumps(report, indent=1))
    print("\n".join(lines))
    return 1 if failed else 0
