"""The training loop, top to bottom: environment, agent, replay, then one loop over environment steps.

    run folder/
      config.json        the resolved config (preset and overrides applied), the code version it
                         started at and (`resumed_at`) the one of each resume
      progress.csv       one row per training episode: step, return, outcome, region, length
      eval.csv           one row per periodic evaluation
      tb/                TensorBoard events (losses, returns, success rate)
      checkpoint.pt      the latest checkpoint: networks, optimizers, replay, RNG states, counters
      final.pt           the last networks (the same format, without replay and optimizers)
      policy.pt          the policy the run ships: final.pt, or with `select_episodes` the best
                         snapshot on validation episodes (`learn.selection`, listed in selection.csv)
      snapshots/         the networks at every checkpoint, candidates for that selection
      best.pt            the policy of the best periodic evaluation (success minus collision rate)

`--resume RUN` continues from checkpoint.pt: a killed run loses at most the steps since the last
checkpoint. Checkpoints are written at the first episode end after every `checkpoint_every_steps`, with
the loop's own state, so a resumed run retraces the one that was killed step for step (the same
losses, episodes and weights); the log rows the killed run wrote after its checkpoint are dropped.
"""

from __future__ import annotations

import csv
import dataclasses
import json
import math
import subprocess
import time
from collections import deque
from pathlib import Path

import numpy as np
import torch

from core.io import atomic_write_bytes, atomic_write_text
from core.observation import LAYOUT
from learn.agents import DDPGAgent, DQNAgent
from learn.checkpoint import CheckpointError, load_checkpoint, restore_rng, rng_state, save_checkpoint
from learn.config import (
    ConfigError,
    TrainConfig,
    from_jsonable,
    to_jsonable,
    validate,
    with_family_defaults,
)
from learn.evaluate import run_episodes, summarize
from learn.hindsight import EpisodeTrace, relabel
from learn.nstep import NStepWindow
from learn.replay import make_replay
from learn.revisit import FailureRevisits
from learn.selection import candidates, select_policy, snapshot_path
from sim.episodes import FamilyEpisodes, FixedEpisode, default_scenario
from sim.scripted import ScriptedReach
from sim.task import Outcome, RewardConfig, SimToReal, TaskConfig, make_env


def code_version() -> str:
    try:
        root = Path(__file__).resolve().parents[1]
        rev = subprocess.run(
            ["git", "-C", str(root), "rev-parse", "--short", "HEAD"], capture_output=True, text=True, timeout=5
        )
        dirty = subprocess.run(
            ["git", "-C", str(root), "status", "--porcelain", "--untracked-files=no"],
            capture_output=True,
            text=True,
            timeout=5,
        )
        return rev.stdout.strip() + ("-dirty" if dirty.stdout.strip() else "") if rev.returncode == 0 else "unknown"
    except (OSError, subprocess.SubprocessError):
        return "unknown"


def recorded_meta(out: Path) -> dict:
    """The run folder's config.json as written, or {} when it is missing or unreadable."""
    try:
        meta = json.loads((out / "config.json").read_text())
    except (OSError, ValueError):
        return {}
    return meta if isinstance(meta, dict) else {}


def make_agent(cfg: TrainConfig, n: int = LAYOUT.size):
    """The agent of `cfg` for observations of `n` floats (options left None take the family's)."""
    cfg = with_family_defaults(cfg)
    if cfg.algo == "dqn":
        return DQNAgent(n, cfg.hidden, cfg.critic_lr, cfg.gamma, cfg.tau, cfg.dqn_epsilon)
    return DDPGAgent(
        n,
        cfg.hidden,
        cfg.actor_lr,
        cfg.critic_lr,
        cfg.gamma,
        cfg.tau,
        cfg.exploration_noise,
        twin_critics=cfg.twin_critics,
        critic_layer_norm=cfg.critic_layer_norm,
        target_noise=cfg.target_noise,
        policy_delay=cfg.policy_delay,
        bc_weight=cfg.demo_bc_weight,
        action_l2=cfg.action_l2,
        action_smoothness=cfg.action_smoothness,
        speed_fraction=cfg.max_speed_fraction,
        approach_slowdown_m=cfg.approach_slowdown_m,
        approach_floor=cfg.approach_floor,
        clearance_slowdown_m=cfg.clearance_slowdown_m,
        clearance_floor=cfg.clearance_floor,
        deployed_actor=cfg.deployed_actor,
    )


def uses_demos(cfg: TrainConfig) -> bool:
    return cfg.algo != "dqn" and cfg.demo_steps > 0 and cfg.demo_bc_weight > 0


def load_agent(checkpoint: Path, older_layout_ok: bool = False, actor: str | None = None):
    """The agent of a checkpoint with its weights (and the config it was trained with). With
    `older_layout_ok`, an agent of an older observation layout (its `obs_size` floats lead this one's).
    `actor` ("online" or "target") overrides the deployed actor the run recorded, in the returned config
    too; CheckpointError for a DQN checkpoint, which has no actor."""
    ck = load_checkpoint(checkpoint, older_layout_ok=older_layout_ok)
    cfg = from_jsonable(ck["config"])
    if actor is not None:
        if cfg.algo == "dqn":
            raise CheckpointError(f"{checkpoint}: a dqn checkpoint has no actor to choose (--actor {actor})")
        cfg = dataclasses.replace(cfg, deployed_actor=actor)
        ck["config"] = {**ck["config"], "deployed_actor": actor}
    agent = make_agent(cfg, ck["layout"].size)
    for k, m in agent.modules().items():
        if k in ck["modules"]:
            m.load_state_dict(ck["modules"][k])
    return agent, cfg, ck


def episode_source_for(cfg: TrainConfig):
    """The episodes of the run's setting, as the periodic evaluation and snapshot selection meet them."""
    if cfg.mode == "single":
        return FixedEpisode(default_scenario(cfg.family), 0)
    return FamilyEpisodes(cfg.family)


def training_source_for(cfg: TrainConfig):
    """The training episodes: the setting's, with failed ones revisited when `revisit_failures` > 0."""
    source = episode_source_for(cfg)
    if cfg.revisit_failures > 0:
        return FailureRevisits(source, cfg.revisit_failures, cfg.revisit_pool, cfg.revisit_tries)
    return source


def policy_fn(agent):
    """Deterministic policy on raw float32 observations, for evaluation."""
    rng = np.random.default_rng(0)
    return lambda obs: agent.act(obs, rng, explore=False)


class _Logs:
    """CSV files appended row by row (flushed, so a kill loses nothing written) and TensorBoard."""

    def __init__(self, out: Path, resume: bool, episodes_done: int = 0) -> None:
        """On resume the rows of episodes after the checkpoint's (`episodes_done`), which the killed
        run wrote and the resumed one runs again, are dropped first."""
        from torch.utils.tensorboard import SummaryWriter

        self.tb = SummaryWriter(str(out / "tb"))
        self._files = {}
        self._writers = {}
        for name, cols in (
            ("progress", ["episode", "step", "return", "outcome", "region", "length", "wall_s", "demo"]),
            (
                "eval",
                [
                    "episode",
                    "step",
                    "success_rate",
                    "collision_rate",
                    "incomplete_rate",
                    "mean_return",
                    "min_clearance_m",
                    "wall_s",
                ],
            ),
        ):
            path = out / f"{name}.csv"
            lines = path.read_text().splitlines(keepends=True) if resume and path.exists() else []
            new = not lines  # (a header is flushed with the first row: a kill before it leaves nothing)
            if not new:
                # A whole row (a kill can cut the last one) of an episode the checkpoint holds.
                kept = [lines[0]] + [
                    ln for ln in lines[1:] if ln.endswith("\n") and int(ln.split(",", 1)[0]) <= episodes_done
                ]
                if len(kept) < len(lines):
                    atomic_write_text(path, "".join(kept))
            f = path.open("w" if new else "a", newline="")
            w = csv.writer(f)
            if new:
                w.writerow(cols)
            self._files[name], self._writers[name] = f, w

    def row(self, name: str, values: list) -> None:
        self._writers[name].writerow(values)
        self._files[name].flush()

    def close(self) -> None:
        for f in self._files.values():
            f.close()
        self.tb.close()


def task_config_for(cfg: TrainConfig) -> TaskConfig:
    """The task a run trains on: the default task with the run's command-path options and reward."""
    reward = RewardConfig(
        collision=cfg.collision_penalty,
        near_clearance=cfg.near_clearance_penalty,
        line_contact=cfg.line_contact_penalty,
    )
    return dataclasses.replace(evaluation_task_for(cfg), reward=reward)


def evaluation_task_for(cfg: TrainConfig) -> TaskConfig:
    """The task a run's policy is validated and evaluated on: its command path, the standard reward
    (the outcome does not depend on the reward; the mean return then compares across runs)."""
    sim2real = dataclasses.replace(SimToReal(), action_delay_steps=cfg.action_delay_steps)
    return TaskConfig(jerk_limited=cfg.jerk_limited, sim2real=sim2real)


def train(cfg: TrainConfig, resume: bool = False, progress=None, extend_to: int | None = None) -> Path:
    """Train and return the run folder. `progress(dict)` is called about once a second, after each
    periodic evaluation ("eval"), for each selection candidate ("selecting") and with the chosen one
    ("selected"). `extend_to` (with `resume`) raises the run's step budget: a finished or killed run
    trains on to that many steps, everything else as recorded; PER's beta then anneals to 1 over
    the new budget, as a run started with it would have. (A run ends mid-episode, so the extension
    starts a new episode where that one was cut off: not a retrace of a run given the larger budget.)
    `cfg` is taken as given: the command applies a preset before the config file and the flags
    (`tools.train_cmd.parse_train_options`); in code, `apply_preset(TrainConfig(preset="paper"))`."""
    cfg = validate(with_family_defaults(cfg))
    out = Path(cfg.out)
    counters = {"global_step": 0, "episode": 0, "updates": 0}
    ckpt = None
    if resume:
        ckpt = load_checkpoint(out / "checkpoint.pt")
        cfg = from_jsonable(ckpt["config"])
        counters = dict(ckpt["counters"])
        if extend_to is not None:
            if extend_to <= counters["global_step"] or extend_to < cfg.total_steps:
                raise ConfigError(
                    f"--total-steps {extend_to:,} would not extend {out}: it has run {counters['global_step']:,} "
                    f"of {cfg.total_steps:,} steps"
                )
            extended_from = cfg.total_steps
            cfg = dataclasses.replace(cfg, total_steps=extend_to)
    elif extend_to is not None:
        raise ConfigError("extend_to is for resuming a run")
    out.mkdir(parents=True, exist_ok=True)
    meta = {
        "config": to_jsonable(cfg),
        "code_version": code_version(),
        "torch": torch.__version__,
        "observation_layout": LAYOUT.to_dict(),
    }
    if resume:
        # The commit the run started at stays its code version; each resume adds the one it ran on.
        earlier = recorded_meta(out)
        if "code_version" in earlier:
            meta["code_version"] = earlier["code_version"]
        meta["resumed_at"] = [*earlier.get("resumed_at", []), code_version()]
        budgets = [*earlier.get("extended_from", []), *([extended_from] if extend_to is not None else [])]
        if budgets:  # the budgets it ran under before this one, oldest first
            meta["extended_from"] = budgets
    atomic_write_text(out / "config.json", json.dumps(meta, indent=1))

    # -- set-up ------------------------------------------------------------------------------
    torch.manual_seed(cfg.seed)
    torch.set_num_threads(cfg.torch_threads)
    rng = np.random.default_rng(cfg.seed)
    task_config = task_config_for(cfg)
    eval_task = evaluation_task_for(cfg)  # validation scores with the standard reward
    env = make_env(training_source_for(cfg), task_config, seed=cfg.seed)
    revisits = env.task.source if isinstance(env.task.source, FailureRevisits) else None
    agent = make_agent(cfg)
    replay = make_replay(
        "prioritized" if cfg.algo == "per-ddpg" else "uniform",
        cfg.buffer_size,
        LAYOUT.size,
        6,
        **({"alpha": cfg.per_alpha, "beta0": cfg.per_beta0, "eps": cfg.per_eps} if cfg.algo == "per-ddpg" else {}),
    )
    # The demonstrations, kept apart from the replay ring for the behaviour-cloning term (room for the
    # last demonstration episode, which may run past demo_steps).
    demos = make_replay("uniform", cfg.demo_steps + 250, LAYOUT.size, 6) if uses_demos(cfg) else None
    if ckpt is not None:
        for k, m in agent.modules().items():
            m.load_state_dict(ckpt["modules"][k])
        for k, o in agent.optimizers().items():
            o.load_state_dict(ckpt["optimizers"][k])
        agent.n_updates = counters["updates"]  # DDPG's delayed actor updates keep their phase
        replay.load_state(ckpt["replay"])
        if demos is not None and ckpt.get("demos") is not None:
            demos.load_state(ckpt["demos"])
        restore_rng(ckpt["rng"], rng, env.task.streams())
    logs = _logs = _Logs(out, resume, counters["episode"])

    def checkpoint(path: Path, with_replay: bool) -> None:
        counters["wall_s"] = time.perf_counter() - t0
        save_checkpoint(
            path,
            config=to_jsonable(cfg),
            counters=counters,
            modules=agent.modules(),
            optimizers=agent.optimizers() if with_replay else {},
            replay=replay.state() if with_replay else None,
            demos=demos.state() if with_replay and demos is not None else None,
            rng=rng_state(rng, env.task.streams()),
            loop={
                "update_debt": update_debt,
                "pending_obs": torch.from_numpy(np.array(seen).reshape(-1, LAYOUT.size)),
                "recent": [bool(r) for r in recent],
                "episode_source": json.dumps(env.task.source.state()),
            },
        )

    # -- the loop ----------------------------------------------------------------------------
    t0 = time.perf_counter() - counters.get("wall_s", 0.0)  # wall_s in the logs runs on across a resume
    last_report = 0.0
    recent = deque(maxlen=50)
    update_debt = 0.0
    seen: list[np.ndarray] = []
    if ckpt is not None and ckpt.get("loop"):
        update_debt = float(ckpt["loop"]["update_debt"])
        seen = list(ckpt["loop"]["pending_obs"].numpy())
        recent.extend(ckpt["loop"]["recent"])
        env.task.source.load_state(json.loads(ckpt["loop"]["episode_source"]))

    def demonstrator():
        """The scripted reach for a new episode while demonstrations last (None after, and for DQN)."""
        if cfg.algo == "dqn" or counters["global_step"] >= cfg.demo_steps:
            return None
        demo = ScriptedReach(env.task.scenario, env.task.episode, seed=counters["episode"])
        return demo if demo.has_goal else None

    ts = env.reset()
    obs = ts.observation["observation"]
    demo = demonstrator()
    if ckpt is None:
        seen.append(obs)
    ep_return, ep_len = 0.0, 0
    trace = EpisodeTrace() if cfg.her_k > 0 else None  # (checkpoints fall between episodes: it starts empty)
    window = NStepWindow(cfg.n_step, cfg.gamma)  # empty between episodes too
    while counters["global_step"] < cfg.total_steps:
        step = counters["global_step"]
        if demo is not None:
            # The agent's own exploration noise, held to the actor's cap in this state (speed limit, approach slowdown).
            action = agent.explore(obs, demo(obs), rng)
        elif step < cfg.learning_starts and cfg.algo == "dqn":
            action = agent.q.actions[rng.integers(agent.n_actions)].numpy().copy()
        elif step < cfg.learning_starts:
            action = rng.uniform(-1, 1, 6)
        else:
            action = agent.act(obs, rng, explore=True)
        tip_before = env.task.clearances.tip_xyz_m.copy()
        ts = env.step(action)
        next_obs = ts.observation["observation"]
        outcome = Outcome(int(ts.observation["outcome"]))
        terminated = outcome in (Outcome.SUCCESS, Outcome.COLLISION, Outcome.CLEARANCE)
        for row in window.push(obs, action, ts.reward, next_obs, terminated):
            replay.add(*row)
        if ts.last():
            for row in window.flush():  # a time limit: what is left, bootstrapped where it stops
                replay.add(*row)
        if trace is not None:
            trace.add(
                obs,
                action,
                ts.reward,
                next_obs,
                terminated,
                outcome == Outcome.SUCCESS,
                tip_before,
                env.task.clearances.tip_xyz_m.copy(),
            )
        if demo is not None and demos is not None:
            demos.add(obs, action, ts.reward, next_obs, float(terminated))
        seen.append(next_obs)
        if len(seen) == 64:  # observation statistics in batches: one update per step costs ~0.2 ms
            agent.observe(np.stack(seen))
            seen.clear()
        ep_return += ts.reward
        ep_len += 1
        counters["global_step"] += 1
        obs = next_obs

        if ts.last():
            counters["episode"] += 1
            if trace is not None:
                rc = task_config.reward
                extra = relabel(
                    trace,
                    cfg.her_k,
                    rng,
                    rc.progress,
                    rc.success,
                    task_config.success_tolerance_m,
                    env.task.episode.target_xyz,
                    cfg.n_step,
                    cfg.gamma,
                )
                for row in zip(extra.obs, extra.action, extra.reward, extra.next_obs, extra.done, extra.steps):
                    replay.add(*row)
                trace = EpisodeTrace()
            if demo is None:  # the progress bar's success rate is the learner's own
                recent.append(outcome == Outcome.SUCCESS)
            if revisits is not None:  # a demonstration's failure is the script's, not the learner's
                revisits.record(None if demo is not None else outcome == Outcome.SUCCESS)
                if counters["episode"] % 100 == 0:
                    logs.tb.add_scalar("train/revisit_pool", len(revisits), counters["global_step"])
                    logs.tb.add_scalar("train/revisits", revisits.revisits, counters["global_step"])
            wall = time.perf_counter() - t0
            logs.row(
                "progress",
                [
                    counters["episode"],
                    counters["global_step"],
                    f"{ep_return:.4f}",
                    outcome.name.lower(),
                    env.task.episode.region,
                    ep_len,
                    f"{wall:.1f}",
                    int(demo is not None),
                ],
            )
            logs.tb.add_scalar("train/return", ep_return, counters["global_step"])
            logs.tb.add_scalar("train/success_50", float(np.mean(recent)) if recent else 0.0, counters["global_step"])
            if counters["episode"] % cfg.eval_every_episodes == 0:
                summary = evaluate_now(cfg, agent, eval_task, counters, logs, t0, progress)
                # Keep the best policy on the validation set (eval_seed; the final evaluation draws
                # other seeds): the policy's success swings by 20 points between evaluations.
                score = summary["success_rate"] - summary["collision_rate"]
                if score > counters.get("best_score", -math.inf):
                    counters["best_score"], counters["best_step"] = score, counters["global_step"]
                    checkpoint(out / "best.pt", with_replay=False)

        if counters["global_step"] >= cfg.learning_starts:
            update_debt += cfg.updates_per_step
            while update_debt >= 1.0:
                batch = replay.sample(cfg.batch_size, rng)
                if demos is not None and len(demos):
                    stats, td = agent.update(batch, demos.sample(cfg.demo_batch_size, rng))
                else:
                    stats, td = agent.update(batch)
                replay.update_priorities(batch.indices, td)
                counters["updates"] += 1
                update_debt -= 1.0
                if counters["updates"] % 1000 == 0:
                    for k, v in stats.items():
                        logs.tb.add_scalar(f"loss/{k}", v, counters["global_step"])
                    if not all(math.isfinite(v) for v in stats.values()):
                        logs.close()
                        raise FloatingPointError(f"non-finite training statistics at step {step}: {stats}")
            replay.advance(counters["global_step"] / cfg.total_steps)

        if ts.last():
            # Between episodes, after this step's updates: all a resumed run needs is in the file.
            if counters["global_step"] - counters.get("checkpoint_step", 0) >= cfg.checkpoint_every_steps:
                counters["checkpoint_step"] = counters["global_step"]
                checkpoint(out / "checkpoint.pt", with_replay=True)
                checkpoint(snapshot_path(out, counters["global_step"]), with_replay=False)
            ts = env.reset()
            obs = ts.observation["observation"]
            demo = demonstrator()
            ep_return, ep_len = 0.0, 0
        now = time.perf_counter()
        if progress and now - last_report > 1.0:
            last_report = now
            progress(
                {
                    **counters,
                    "total_steps": cfg.total_steps,
                    "sps": counters["global_step"] / (now - t0 + 1e-9),
                    "success_50": float(np.mean(recent)) if recent else 0.0,
                }
            )

    checkpoint(out / "checkpoint.pt", with_replay=True)
    checkpoint(out / "final.pt", with_replay=False)
    _logs.close()
    if cfg.select_episodes > 0:
        pool = candidates(out, out / "final.pt", counters["global_step"], cfg.select_window)
        best = select_policy(out, pool, lambda path: validate_snapshot(cfg, path, eval_task), progress)
        if progress:
            progress({"selected": best})
    else:
        atomic_write_bytes(out / "policy.pt", (out / "final.pt").read_bytes())
        (out / "selection.csv").unlink(missing_ok=True)  # a previous run's, in this folder
    return out


def validate_snapshot(cfg: TrainConfig, path: Path, task_config: TaskConfig) -> dict:
    """A snapshot's deterministic policy on the `select_episodes` validation episodes."""
    agent, _, _ = load_agent(path)
    recs = run_episodes(policy_fn(agent), episode_source_for(cfg), cfg.select_episodes, task_config, cfg.select_seed)
    return summarize(recs)


def evaluate_now(
    cfg: TrainConfig, agent, task_config: TaskConfig, counters: dict, logs: _Logs, t0: float, progress
) -> dict:
    """Deterministic policy on the fixed evaluation set (same episodes every time: eval_seed)."""
    recs = run_episodes(policy_fn(agent), episode_source_for(cfg), cfg.eval_episodes, task_config, cfg.eval_seed)
    s = summarize(recs)
    logs.row(
        "eval",
        [
            counters["episode"],
            counters["global_step"],
            s["success_rate"],
            s["collision_rate"],
            s["incomplete_rate"],
            f"{s['mean_return']:.4f}",
            f"{s['min_clearance_m']:.4f}",
            f"{time.perf_counter() - t0:.1f}",
        ],
    )
    for k in ("success_rate", "collision_rate", "incomplete_rate", "mean_return"):
        logs.tb.add_scalar(f"eval/{k}", s[k], counters["global_step"])
    if progress:
        progress({**counters, "eval": s})
    return s
