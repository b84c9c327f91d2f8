"""`hotstick sweep`: algorithms x seeds as parallel training processes, then evaluation and the tables.

Resumable: a run with a policy.pt is done and skipped, a run with only a checkpoint is resumed; an
evaluation JSON of the sweep's evaluation seed is kept, any other is done again. A run folder with
only a policy.pt and its evaluation (a shipped policy trained elsewhere) enters the tables, not the
curves or the convergence column. Each process writes its own log (RUN.log). The tables give
mean +- std across seeds; the curves are the paper's figures 5 and 6 (reward and success against
episodes, shaded spread).
"""

from __future__ import annotations

import json
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

from hotstick.core.io import atomic_write_text


def _launch(args: list[str], log: Path) -> subprocess.Popen:
    f = log.open("a")
    return subprocess.Popen([sys.executable, "-m", "hotstick.tools.cli", *args], stdout=f, stderr=subprocess.STDOUT)


def _run_all(jobs: list[tuple[list[str], Path]], parallel: int, label: str) -> list[int]:
    running: list[tuple[subprocess.Popen, Path]] = []
    codes = []
    queue = list(jobs)
    while queue or running:
        while queue and len(running) < parallel:
            args, log = queue.pop(0)
            print(f"{label}: start {' '.join(args[:8])} ... (log {log})", flush=True)
            running.append((_launch(args, log), log))
        time.sleep(2.0)
        for p, log in list(running):
            if p.poll() is not None:
                running.remove((p, log))
                codes.append(p.returncode)
                print(f"{label}: {'done' if p.returncode == 0 else f'FAILED ({p.returncode})'}: {log}", flush=True)
    return codes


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
) -> int:
    from hotstick.learn.curves import episodes_to_converge, plot_curves, read_progress

    out.mkdir(parents=True, exist_ok=True)
    train_jobs, runs = [], {}
    for algo in algos:
        for seed in seeds:
            run = out / f"{family}-{mode}-{algo}-s{seed}"
            runs.setdefault(algo, []).append(run)
            if (run / "policy.pt").exists():
                continue
            if (run / "checkpoint.pt").exists():
                args = ["train", "--resume", str(run)]
            else:
                args = [
                    "train",
                    "--algo",
                    algo,
                    "--family",
                    family,
                    "--mode",
                    mode,
                    "--seed",
                    str(seed),
                    "--out",
                    str(run),
                    *train_args,
                ]
            train_jobs.append((args, out / f"{run.name}.log"))
    if any(c != 0 for c in _run_all(train_jobs, parallel, "train")):
        print("some training runs failed; see their logs", file=sys.stderr)
        return 1

    eval_jobs = []
    for algo_runs in runs.values():
        for run in algo_runs:
            js = run / _eval_name(family, mode, eval_episodes)
            if not _evaluated_with(js, eval_seed):
                eval_jobs.append(
                    (
                        [
                            "eval",
                            "--policy",
                            str(run / "policy.pt"),
                            "--scenarios",
                            family,
                            "--episodes",
                            str(eval_episodes),
                            "--seed",
                            str(eval_seed),
                            "--json",
                            str(js),
                            "--quiet",
                            # Single-target runs are judged on their own target (train's FixedEpisode).
                            *(["--episode", "0"] if mode == "single" else []),
                        ],
                        out / f"{run.name}.eval.log",
                    )
                )
    if any(c != 0 for c in _run_all(eval_jobs, parallel, "eval")):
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
    return 0
