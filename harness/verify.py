"""The safety verification (`hotstick verify-safety`): try hard to break the safety layer in the
MuJoCo task, count every failure.

Each episode runs the layer at the physics rate (500 Hz) between a nominal policy (at the policy
rate) and the simulated drives: the setpoint's velocity plus a position correction goes to the
velocity servos, as a drive's position loop would. The nominal policies are the adversaries of
`harness.adversaries` and, when given, a trained policy.

At every physics step it counts: a conductive capsule inside the MAD of the true (jittered) scene,
any contact of arm or tool with an obstacle, the ground or a conductor the tool must not touch, and
any joint beyond its position range or 5 % beyond its speed limit. With no failure in N episodes,
the 95 % upper bound on the per-episode failure probability is 3/N (the rule of three).

Episodes run in chunks of `CHUNK_EPISODES`, each with an environment and a random stream seeded by
(seed, chunk): a chunk gives the same counts alone, in a worker or after a restart, so a killed run
resumes from its finished chunks and a failed episode is replayed exactly (`replay`).
"""

from __future__ import annotations

import math
from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from hotstick.core.robot import DQ_MAX_RAD_S, N_JOINTS, Q_MAX_RAD, Q_MIN_RAD
from hotstick.deploy.onnx_policy import file_sha256
from hotstick.harness.adversaries import ADVERSARIES, LayerPerScene, NominalPolicy, drive_to_setpoint, nominal_policy
from hotstick.harness.backend import Backend, Runner
from hotstick.harness.parts import chunk_length, open_parts, write_part
from hotstick.safety.filter import SafetyConfig
from hotstick.sim.episodes import FamilyEpisodes
from hotstick.sim.task import TaskConfig, make_env

CONTACT_SETTLE_STEPS = 50  # physics steps after a contact before tracking is measured again
HIST_US = 20_000  # compute-time histogram range


_SUMMED = (
    "episodes",
    "physics_steps",
    "clearance_violations",
    "collisions",
    "limit_violations",
    "episodes_with_failure",
    "interventions",
    "brakes",
    "backups",
    "successes",
    "tracking_exceeded",
    "contact_steps",
)
_SCALARS = (*_SUMMED, "min_clearance_m", "max_tracking_error_m", "compute_max_us")


@dataclass
class Counts:
    episodes: int = 0
    physics_steps: int = 0
    clearance_violations: int = 0
    collisions: int = 0
    limit_violations: int = 0
    episodes_with_failure: int = 0
    interventions: int = 0
    brakes: int = 0
    backups: int = 0
    """Cycles in which the monitor refused a setpoint and the layer followed the last verified stop."""
    min_clearance_m: float = math.inf
    successes: int = 0
    max_tracking_error_m: float = 0.0
    """Largest distance between a capsule point of the arm and the same point at the setpoint."""
    tracking_exceeded: int = 0
    """Physics steps at which that distance passed the layer's tracking budget."""
    contact_steps: int = 0
    """Physics steps with any contact (tracking is not measured there; a forbidden contact is a collision)."""
    compute_hist: np.ndarray = field(default_factory=lambda: np.zeros(HIST_US + 1, np.int64))
    """Layer compute time per cycle in whole microseconds (the last bin holds everything longer)."""
    compute_max_us: float = 0.0
    brake_causes: Counter = field(default_factory=Counter)
    episode_return: float = 0.0
    """The task's reward summed over the control steps of one trained-policy episode (not summed
    across episodes, not in the report: `hotstick eval --safety on` reads it per episode)."""

    def add_compute(self, us: float) -> None:
        self.compute_hist[min(HIST_US, int(us))] += 1
        self.compute_max_us = max(self.compute_max_us, us)

    def add(self, other: Counts) -> None:
        for k in _SUMMED:
            setattr(self, k, getattr(self, k) + getattr(other, k))
        self.min_clearance_m = min(self.min_clearance_m, other.min_clearance_m)
        self.max_tracking_error_m = max(self.max_tracking_error_m, other.max_tracking_error_m)
        self.brake_causes.update(other.brake_causes)
        self.compute_hist += other.compute_hist
        self.compute_max_us = max(self.compute_max_us, other.compute_max_us)

    def to_dict(self) -> dict:
        d = {k: getattr(self, k) for k in _SCALARS}
        d["min_clearance_m"] = None if math.isinf(self.min_clearance_m) else self.min_clearance_m
        nz = np.flatnonzero(self.compute_hist)
        d["compute_hist"] = {str(int(i)): int(self.compute_hist[i]) for i in nz}
        d["brake_causes"] = dict(self.brake_causes)
        return d

    @classmethod
    def from_dict(cls, d: dict) -> Counts:
        c = cls(**{k: d[k] for k in _SCALARS if k != "min_clearance_m"})
        c.min_clearance_m = math.inf if d["min_clearance_m"] is None else d["min_clearance_m"]
        for i, v in d["compute_hist"].items():
            c.compute_hist[int(i)] = v
        c.brake_causes = Counter(d["brake_causes"])
        return c

    def report(self) -> dict:
        n = max(1, self.episodes)
        failures = self.clearance_violations + self.collisions + self.limit_violations
        return {
            "episodes": self.episodes,
            "physics_steps": self.physics_steps,
            "clearance_violations": self.clearance_violations,
            "collisions": self.collisions,
            "limit_violations": self.limit_violations,
            "episodes_with_failure": self.episodes_with_failure,
            "failure_rate_upper_95": (3.0 / n) if failures == 0 else None,
            "min_clearance_m": None if math.isinf(self.min_clearance_m) else self.min_clearance_m,
            "intervention_rate": self.interventions / max(1, self.physics_steps),
            "brakes": self.brakes,
            "backups": self.backups,
            "success_rate": self.successes / n,
            "cycle_compute_us": _hist_percentiles(self.compute_hist, self.compute_max_us),
            "max_tracking_error_m": self.max_tracking_error_m,
            "tracking_exceeded": self.tracking_exceeded,
            "contact_steps": self.contact_steps,
            "brake_causes": dict(self.brake_causes.most_common()),
        }


def _hist_percentiles(hist: np.ndarray, max_us: float) -> dict:
    """Median and p99 from a 1 us histogram (exact to the microsecond), and the maximum."""
    n = int(hist.sum())
    if n == 0:
        return {}
    cum = np.cumsum(hist)
    p50, p99 = (float(np.searchsorted(cum, q * n)) for q in (0.5, 0.99))
    return {"p50": p50, "p99": p99, "max": max_us}


TRACE_COLUMNS = (
    "t_s",
    "tracking_error_m",
    "min_clearance_m",
    "tip_to_target_m",
    "contacts",
    "clearance_violation",
    "collision",
    "limit_violation",
    "braking",
    "backup",
    "filter_status",
    "active",
    "cause",
)
"""Columns of a replayed episode's per-physics-step trace (`verify-safety --replay`)."""


def _tracking_error_m(kin, q_rad: np.ndarray, setpoint_q_rad: np.ndarray) -> float:
    """The largest distance between a capsule point of the arm and the same point at the setpoint."""
    return float(np.sqrt(np.max(np.sum((kin.points(q_rad) - kin.points(setpoint_q_rad)) ** 2, axis=1))))


def run_episode(
    env,
    layer_for: LayerPerScene,
    nominal_kind: str,
    rng: np.random.Generator,
    duration_s: float,
    policy: NominalPolicy | None = None,
    trace: list | None = None,
    on_reset: Callable[[object], object] | None = None,
) -> Counts:
    """One episode of `duration_s` (or to the target, for a trained `policy`) with the layer between
    the nominal policy and the drives, every physics step counted; with `trace`, a row per step.
    `on_reset(task)` is called at the episode's start (a staged policy plans its transfer there)."""
    ts = env.reset()
    task, physics = env.task, env.physics
    if on_reset is not None:
        on_reset(task)
    layer = layer_for(task)
    kin = task.kinematics
    q0 = physics.data.qpos[:N_JOINTS].copy()
    layer.rearm(q0)
    substeps = round(task.config.control_timestep_s / physics.timestep())
    c = Counts(episodes=1)
    nominal = policy if policy is not None else nominal_policy(nominal_kind, rng, task, layer)
    obs = ts.observation["observation"]
    v_nom = np.zeros(N_JOINTS)
    steps = int(duration_s / physics.timestep())
    failed = False
    last_contact = -(10**9)
    for i in range(steps):
        if i % substeps == 0:
            obs = task.get_observation(physics)["observation"]  # with the layer's last setpoint (below)
            v_nom = np.asarray(nominal(obs, i // substeps), float)
        r = layer.step(v_nom, physics.data.qpos[:N_JOINTS].copy(), physics.data.qvel[:N_JOINTS].copy())
        c.add_compute(r.compute_s * 1e6)
        c.interventions += int(r.intervened)
        c.backups += int(r.backup)
        sp = r.setpoint
        task.set_command_state(sp.dq_rad_s, sp.ddq_rad_s2)  # what the controller's observation carries
        drive_to_setpoint(physics, sp)
        c.physics_steps += 1
        q, dq = physics.data.qpos[:N_JOINTS], physics.data.qvel[:N_JOINTS]
        # The tracking budget is about free motion: while the arm touches anything (in practice the
        # tool pressing on the conductor it works on, which is allowed) and for 0.1 s after, the
        # contact holds it back from its setpoint by design; those steps are counted apart.
        last_contact = i if physics.data.ncon else last_contact
        free = i - last_contact > CONTACT_SETTLE_STEPS
        lag = _tracking_error_m(kin, q, sp.q_rad) if free or trace is not None else math.nan
        if free:
            c.max_tracking_error_m = max(c.max_tracking_error_m, lag)
            c.tracking_exceeded += int(lag > layer.cfg.tracking_error_m)
        else:
            c.contact_steps += 1
        clear = task.true_clearances(q)
        m = clear.min_conductor_margin_m
        c.min_clearance_m = min(c.min_clearance_m, m if math.isfinite(m) else float(clear.obstacle_distance_m.min()))
        bad_c = m < 0.0
        bad_x = task.forbidden_contact(physics)
        bad_l = bool(np.any(q < Q_MIN_RAD) or np.any(q > Q_MAX_RAD) or np.any(np.abs(dq) > 1.05 * DQ_MAX_RAD_S))
        c.clearance_violations += int(bad_c)
        c.collisions += int(bad_x)
        c.limit_violations += int(bad_l)
        failed = failed or bad_c or bad_x or bad_l
        if trace is not None:
            fr = r.filter
            trace.append(
                (
                    float(physics.data.time),
                    lag,
                    m if math.isfinite(m) else float(clear.obstacle_distance_m.min()),
                    float(np.linalg.norm(clear.tip_xyz_m - task.episode.target_xyz)),
                    int(physics.data.ncon),
                    int(bad_c),
                    int(bad_x),
                    int(bad_l),
                    int(r.braking),
                    int(r.backup),
                    fr.status.name if fr is not None else "",
                    fr.active if fr is not None else "",
                    r.cause,
                )
            )
        if policy is not None:
            reached = np.linalg.norm(clear.tip_xyz_m - task.episode.target_xyz) <= task.config.success_tolerance_m
            if reached or (i + 1) % substeps == 0:
                c.episode_return += task.evaluate_step(physics)
            if reached:
                c.successes += 1
                break
    c.brakes += int(layer.braking)
    if layer.braking:
        c.brake_causes[layer.cause.split(" (")[0]] += 1
    c.episodes_with_failure += int(failed)
    return c


CHUNK_EPISODES = 25
"""Episodes per chunk: the unit of parallel work and of resumption (one small JSON file each)."""


def _kinds(policy_path: Path | None) -> list[str]:
    """The nominal policies of a verification, in the order episodes cycle through them."""
    return list(ADVERSARIES) + (["trained"] if policy_path else [])


def chunk_family_and_start(chunk: int, families: tuple[str, ...], starts: tuple[str, ...]) -> tuple[str, str]:
    """The family and the start envelope of a chunk: chunks cycle through the families, and through
    the start kinds once per round of families."""
    return families[chunk % len(families)], starts[(chunk // len(families)) % len(starts)]


def _chunk_start(
    chunk: int, families: tuple[str, ...], seed: int, policy_path: Path | None, starts: tuple[str, ...] = ("ready",)
):
    """What a chunk's episodes run with: the nominal kinds, the trained policy (the stack: a planned
    transfer first from a start outside the ready envelope, `harness.staged`), the family, the start
    kind, and a fresh env, RNG and layer cache seeded by (seed, chunk)."""
    kinds = _kinds(policy_path)
    trained = None
    if policy_path is not None:
        from hotstick.deploy.onnx_policy import OnnxPolicy
        from hotstick.harness.staged import StagedPolicy

        onnx = OnnxPolicy(policy_path)
        trained = StagedPolicy(lambda obs: onnx.infer(obs).action_rad_s.astype(float))
    family, start = chunk_family_and_start(chunk, families, starts)
    env_seed, rng_seed = np.random.SeedSequence([seed, chunk]).generate_state(2)
    env = make_env(FamilyEpisodes(family, start=start), TaskConfig(), seed=int(env_seed))
    layers = LayerPerScene(SafetyConfig())
    return kinds, trained, family, start, env, np.random.default_rng(int(rng_seed)), layers


def _run(env, layers, kind: str, rng, duration_s: float, trained, trace=None) -> Counts:
    """One episode of a chunk: an adversary, or the trained policy with its transfer planned at the start."""
    if kind != "trained":
        return run_episode(env, layers, kind, rng, duration_s, None, trace)
    return run_episode(env, layers, kind, rng, duration_s, lambda obs, k: trained(obs), trace, on_reset=trained.start)


def run_chunk(
    chunk: int,
    n: int,
    families: tuple[str, ...],
    seed: int,
    duration_s: float,
    policy_path: Path | None,
    size: int,
    starts: tuple[str, ...] = ("ready",),
) -> dict:
    """Episodes `chunk * size ...` of a verification: a fresh env and RNG seeded by (seed, chunk), so a
    chunk gives the same counts whether it runs alone, in a worker, or after a restart."""
    kinds, trained, family, start, env, rng, layer_for = _chunk_start(chunk, families, seed, policy_path, starts)
    per = {k: Counts() for k in kinds}
    failed = []
    for e in range(n):
        kind = kinds[(chunk * size + e) % len(kinds)]
        c = _run(env, layer_for, kind, rng, duration_s, trained)
        per[kind].add(c)
        if c.clearance_violations + c.collisions + c.limit_violations + c.tracking_exceeded:
            failed.append(
                {
                    "replay": f"{chunk}:{e}",
                    "policy": kind,
                    "family": family,
                    "start": start,
                    **{k: getattr(c, k) for k in ("clearance_violations", "collisions", "limit_violations")},
                    "tracking_exceeded": c.tracking_exceeded,
                }
            )
    return {
        "chunk": chunk,
        "episodes": n,
        "family": family,
        "start": start,
        "per_policy": {k: c.to_dict() for k, c in per.items()},
        "failed_episodes": failed,
    }


def replay(
    chunk: int,
    episode: int,
    families: tuple[str, ...],
    seed: int,
    duration_s: float,
    policy_path: Path | None,
    size: int = CHUNK_EPISODES,
    starts: tuple[str, ...] = ("ready",),
) -> tuple[str, Counts, list[tuple]]:
    """Episode `episode` of chunk `chunk` exactly as the verification ran it (the chunk's env and RNG
    advance through the episodes before it), with a trace of every physics step of that episode."""
    if not 0 <= episode < size:
        raise ValueError(f"episode {episode} is not in a chunk of {size}")
    kinds, trained, _, _, env, rng, layer_for = _chunk_start(chunk, families, seed, policy_path, starts)
    trace: list[tuple] = []
    for e in range(episode + 1):
        kind = kinds[(chunk * size + e) % len(kinds)]
        c = _run(env, layer_for, kind, rng, duration_s, trained, trace if e == episode else None)
    return kind, c, trace


def verify(
    episodes: int,
    families: tuple[str, ...],
    seed: int,
    duration_s: float,
    policy_path: Path | None,
    progress: Callable[[str, int, int], None] | None = None,
    workers: int = 1,
    parts_dir: Path | None = None,
    chunk_size: int = CHUNK_EPISODES,
    starts: tuple[str, ...] = ("ready",),
    backend: Backend | None = None,
) -> dict:
    """Run (or resume) a verification of `episodes` episodes in chunks; merge the counts. Chunks
    cycle through `families` and, per round of them, through the start envelopes `starts`.

    With `parts_dir`, each finished chunk is written there atomically and reused by a later call with
    the same families, seed, duration and policy: a killed run resumes, and a larger `episodes`
    extends a smaller run. A folder from a different set-up is refused rather than mixed in. Chunks
    run on `backend` (by default `workers` local processes); the counts do not depend on where."""
    meta = {
        "families": list(families),
        "seed": seed,
        "duration_s": duration_s,
        "policy_sha256": file_sha256(policy_path) if policy_path else None,
        "chunk_size": chunk_size,
        "code_sha256": code_fingerprint(),
    }
    if tuple(starts) != ("ready",):
        meta["starts"] = list(starts)
    done: dict[int, dict] = {}
    if parts_dir is not None:
        for part in open_parts(parts_dir, meta, "verification"):
            if part["episodes"] == chunk_length(episodes, part["chunk"], chunk_size):
                done[part["chunk"]] = part
    n_chunks = math.ceil(episodes / chunk_size)
    todo = [k for k in range(n_chunks) if k not in done]
    finished = sum(p["episodes"] for k, p in done.items() if k < n_chunks)
    if progress and done:
        progress("resumed", finished, episodes)

    def keep(part: dict) -> None:
        nonlocal finished
        done[part["chunk"]] = part
        if parts_dir is not None:
            write_part(parts_dir, part["chunk"], part)
        finished += part["episodes"]
        if progress:
            progress(part["family"], finished, episodes)

    args = [
        (k, chunk_length(episodes, k, chunk_size), families, seed, duration_s, policy_path, chunk_size, starts)
        for k in todo
    ]
    with Runner(backend or Backend(workers=workers)) as runner:
        for _, part in runner.map_unordered(run_chunk, args):
            keep(part)

    kinds = _kinds(policy_path)
    per = {k: Counts() for k in kinds}
    per_start = {s: Counts() for s in starts}
    total = Counts()
    for k in range(n_chunks):
        start = done[k].get("start", "ready")
        for kind, d in done[k]["per_policy"].items():
            c = Counts.from_dict(d)
            per[kind].add(c)
            per_start[start].add(c)
            total.add(c)
    cfg = SafetyConfig()
    report = total.report()
    report["families"] = list(families)
    report["seed"] = seed
    report["duration_s"] = duration_s
    report["code_sha256"] = meta["code_sha256"]
    report["per_policy"] = {k: v.report() for k, v in per.items()}
    report["starts"] = list(starts)
    report["per_start"] = {k: v.report() for k, v in per_start.items()}
    # Where the failures were, to replay with `verify-safety --replay CHUNK:EPISODE`.
    report["failed_episodes"] = [f for k in range(n_chunks) for f in done[k].get("failed_episodes", [])][:100]
    report["config"] = {
        "clearance_margin_m": cfg.clearance_margin_m,
        "contact_margin_m": cfg.contact_margin_m,
        "tracking_error_m": cfg.tracking_error_m,
        "barrier_rate_per_s": cfg.barrier_rate_per_s,
        "cycle_s": cfg.cycle_s,
    }
    return report


_VERIFIED_CODE = ("core", "safety", "sim", "harness/verify.py", "harness/adversaries.py", "harness/staged.py")


def code_fingerprint(entries: tuple[str, ...] = _VERIFIED_CODE) -> str:
    """One hash of the sources a verification's figures depend on (the layer, the task, the counting;
    or the folders and files `entries` names): chunks computed by other code are refused rather than
    merged into one report."""
    import hashlib

    root = Path(__file__).resolve().parents[1]
    h = hashlib.sha256()
    for entry in entries:
        path = root / entry
        sources = sorted(f for f in path.rglob("*") if f.suffix in (".py", ".c")) if path.is_dir() else [path]
        for f in sources:  # the C kernels too: they compute what the Python around them reports
            h.update(str(f.relative_to(root)).encode() + b"\0" + f.read_bytes())
    return h.hexdigest()
