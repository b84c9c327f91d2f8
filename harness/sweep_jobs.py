"""The runs of a sweep (`hotstick train` and `hotstick eval` commands) as processes on this machine or
as Ray tasks, each with its log, reported as they go: steps, success and steps per second.

Every job names its files relative to the sweep folder. A job runs in that folder when it lands on
this machine's Ray node (or with the local backend); on another node it runs in a temporary folder
that receives the files it needs (a checkpoint to resume, a policy to evaluate) and sends back what
it wrote, so the run folders end up where the local backend puts them. A job whose worker dies is
run again by Ray (from the checkpoint this machine holds); a job that fails is reported and the
others go on.
"""

from __future__ import annotations

import csv
import functools
import io
import os
import shutil
import subprocess
import sys
import tarfile
import tempfile
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

from hotstick.harness.backend import Backend, Runner, die_with_parent

REPORT_EVERY_S = 60.0
"""Seconds between progress lines of the running jobs."""
SUCCESS_WINDOW = 100
"""Training episodes over which a job's progress line gives the success rate."""


@dataclass(frozen=True)
class Job:
    args: tuple[str, ...]
    """`hotstick` command-line arguments, paths relative to the sweep folder."""
    run: str
    """The run folder the job works in (relative)."""
    log: str
    """Its log file (relative)."""
    sends: tuple[str, ...] = ()
    """Files or folders (relative) the job reads, copied to a worker on another machine."""
    returns: tuple[str, ...] = ()
    """Files or folders (relative) the job writes, copied back from a worker on another machine."""


def trial_progress(run_dir: Path) -> str:
    """One line of a training run's progress.csv: steps, the learner's success over its last
    episodes (scripted demonstrations left out), steps per second."""
    path = Path(run_dir) / "progress.csv"
    rows = list(csv.DictReader(path.open())) if path.exists() else []
    if not rows:
        return "starting"
    step, wall = int(rows[-1]["step"]), float(rows[-1]["wall_s"])
    recent = [r for r in rows if r.get("demo", "0") != "1"][-SUCCESS_WINDOW:]
    success = (
        f"success {100 * sum(r['outcome'] == 'success' for r in recent) / len(recent):.0f} % (last {len(recent)})"
        if recent
        else "demonstrations so far"
    )
    return f"{step:,} steps, {success}, {step / max(wall, 1e-9):.0f} steps/s"


def _launch(job: Job, cwd: Path) -> subprocess.Popen:
    with (cwd / job.log).open("a") as log:
        return subprocess.Popen(
            [sys.executable, "-m", "hotstick.tools.cli", *job.args],
            cwd=cwd,
            stdout=log,
            stderr=subprocess.STDOUT,
            preexec_fn=functools.partial(die_with_parent, os.getpid()),
        )


def pack(root: Path, names: tuple[str, ...]) -> bytes:
    """The files and folders `names` (relative to `root`, those that exist) as a tar.gz."""
    buf = io.BytesIO()
    with tarfile.open(fileobj=buf, mode="w:gz") as tar:
        for name in names:
            if (root / name).exists():
                tar.add(root / name, arcname=name)
    return buf.getvalue()


def unpack(data: bytes, root: Path) -> None:
    with tarfile.open(fileobj=io.BytesIO(data), mode="r:gz") as tar:
        tar.extractall(root, filter="data")


def run_job(job: Job, sweep_dir: str, sent: bytes | None, driver_node: str | None, board=None) -> tuple[int, bytes]:
    """A Ray task: the job's command, in the sweep folder when on the driver's node, else in a
    temporary folder filled from `sent`. Its exit status and, from another node, what it wrote."""
    import ray

    here = ray.get_runtime_context().get_node_id()
    in_place = here == driver_node
    cwd = Path(sweep_dir) if in_place else Path(tempfile.mkdtemp(prefix="hotstick-job-"))
    try:
        if not in_place and sent:
            unpack(sent, cwd)
        (cwd / job.run).mkdir(parents=True, exist_ok=True)
        p = _launch(job, cwd)
        while p.poll() is None:
            time.sleep(min(10.0, REPORT_EVERY_S))
            if board is not None:
                board.report.remote(job.run, trial_progress(cwd / job.run))
        if board is not None:
            board.report.remote(job.run, trial_progress(cwd / job.run))
        return p.returncode, b"" if in_place else pack(cwd, (*job.returns, job.log))
    finally:
        if not in_place:
            shutil.rmtree(cwd, ignore_errors=True)


class ProgressBoard:
    """A Ray actor the jobs report their progress lines to, wherever they run."""

    def __init__(self) -> None:
        self.lines: dict[str, str] = {}

    def report(self, run: str, line: str) -> None:
        self.lines[run] = line

    def read(self) -> dict[str, str]:
        return dict(self.lines)


def run_jobs(
    jobs: list[Job], sweep_dir: Path, backend: Backend, label: str, parallel: int, say: Callable[[str], None] = print
) -> list[str]:
    """Run `jobs`; the runs that failed (their logs say why)."""
    if not jobs:
        return []
    if backend.kind == "ray":
        return _run_on_ray(jobs, sweep_dir, backend, label, say)
    return _run_here(jobs, sweep_dir, parallel, label, say)


def _run_here(jobs: list[Job], sweep_dir: Path, parallel: int, label: str, say) -> list[str]:
    running: list[tuple[subprocess.Popen, Job]] = []
    failed: list[str] = []
    queue = list(jobs)
    last = time.monotonic()
    while queue or running:
        while queue and len(running) < parallel:
            job = queue.pop(0)
            say(f"{label}: start {job.run} ({' '.join(job.args[:6])} ..., log {job.log})")
            (sweep_dir / job.run).mkdir(parents=True, exist_ok=True)
            running.append((_launch(job, sweep_dir), job))
        time.sleep(2.0)
        for p, job in list(running):
            if p.poll() is not None:
                running.remove((p, job))
                if p.returncode != 0:
                    failed.append(job.run)
                say(f"{label}: {'done' if p.returncode == 0 else f'FAILED ({p.returncode})'}: {job.run}")
        if running and time.monotonic() - last >= REPORT_EVERY_S:
            last = time.monotonic()
            for _, job in running:
                say(f"  {job.run}: {trial_progress(sweep_dir / job.run)}")
    return failed


def _run_on_ray(jobs: list[Job], sweep_dir: Path, backend: Backend, label: str, say) -> list[str]:
    failed: list[str] = []
    with Runner(backend) as runner:
        ray = runner.ray
        board = ray.remote(num_cpus=0)(ProgressBoard).remote()
        driver_node = ray.get_runtime_context().get_node_id()
        last = [time.monotonic()]

        def tick() -> None:
            if time.monotonic() - last[0] >= REPORT_EVERY_S:
                last[0] = time.monotonic()
                for run, line in sorted(ray.get(board.read.remote()).items()):
                    say(f"  {run}: {line}")

        def calls():
            for job in jobs:
                say(f"{label}: submit {job.run} ({' '.join(job.args[:6])} ..., log {job.log})")
                yield job, str(sweep_dir.resolve()), pack(sweep_dir, job.sends), driver_node, board

        lost: list[tuple[int, str]] = []
        for i, (rc, back) in runner.map_unordered(run_job, calls(), tick=tick, failures=lost):
            job = jobs[i]
            if back:
                unpack(back, sweep_dir)
            if rc != 0:
                failed.append(job.run)
            say(f"{label}: {'done' if rc == 0 else f'FAILED ({rc})'}: {job.run}")
        for i, why in lost:  # the job's worker was lost after Ray's retries, or the task could not run
            failed.append(jobs[i].run)
            say(f"{label}: FAILED: {jobs[i].run}: {why}")
    return failed
