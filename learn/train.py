"""The training loop, top to bottom: start or resume, build, then one loop over environment steps.

    run folder/
      config.json, progress.csv, eval.csv, tb/   the recorded config and the logs (`learn.run_files`)
      checkpoint.pt      the latest checkpoint: networks, optimizers, replay, RNG states, counters
      final.pt           the last networks (the same format, without replay and optimizers)
      policy.pt          the policy the run ships: final.pt, or with `select_episodes` the best
                         snapshot on validation episodes (`learn.selection`, listed in selection.csv)
      snapshots/         the networks at every checkpoint, candidates for that selection
      best.pt            the policy of the best periodic evaluation (success minus collision rate)

Each environment step is four phases: act (demonstration, warm-up or the exploring actor), store (the
n-step window, the hindsight trace, the observation statistics), end the episode when it ends (its
hindsight copies, its log row, the periodic evaluation) and learn (the updates the step has earned).

`--resume RUN` continues from checkpoint.pt: a killed run loses at most the steps since the last
checkpoint. Checkpoints are written at the first episode end after every `checkpoint_every_steps`, with
the loop's own state (`LoopState`), so a resumed run retraces the one that was killed step for step
(the same losses, episodes and weights); the log rows the killed run wrote after its checkpoint are
dropped.
"""

from __future__ import annotations

import dataclasses
import json
import math
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch

from hotstick.core.io import atomic_write_bytes
from hotstick.core.observation import LAYOUT
from hotstick.core.robot import N_JOINTS
from hotstick.learn.agents import DDPGAgent, DQNAgent, load_agent, make_agent
from hotstick.learn.checkpoint import load_checkpoint, restore_rng, rng_state, save_checkpoint
from hotstick.learn.config import ConfigError, TrainConfig, from_jsonable, to_jsonable, validate, with_family_defaults
from hotstick.learn.evaluate import run_episodes, summarize
from hotstick.learn.hindsight import EpisodeTrace, relabel
from hotstick.learn.nstep import NStepWindow
from hotstick.learn.replay import UniformReplay, make_replay
from hotstick.learn.revisit import FailureRevisits
from hotstick.learn.run_files import RunLogs, remove_stale_temporaries, write_run_config
from hotstick.learn.selection import candidates, select_policy, snapshot_path
from hotstick.learn.tasks import episode_source_for, evaluation_task_for, task_config_for, training_source_for
from hotstick.sim.scripted import ScriptedReach
from hotstick.sim.task import Outcome, TaskConfig, make_env

Progress = Callable[[dict], None]
"""Called about once a second with the counters, after each periodic evaluation ("eval"), for each
selection candidate ("selecting") and with the chosen one ("selected")."""

OBSERVE_BATCH = 64
"""Observations gathered before the normalizer's statistics are updated (one update per step costs ~0.2 ms)."""
RECENT_EPISODES = 50
"""Episodes in the progress bar's trailing success rate."""


def uses_demos(cfg: TrainConfig) -> bool:
    return cfg.algo != "dqn" and cfg.demo_steps > 0 and cfg.demo_bc_weight > 0


def policy_fn(agent):
    """Deterministic policy on raw float32 observations, for evaluation."""
    rng = np.random.default_rng(0)
    return lambda obs: agent.act(obs, rng, explore=False)


@dataclass
class Counters:
    """What a run has done; a checkpoint keeps them as `counters`."""

    global_step: int = 0
    episode: int = 0
    updates: int = 0
    wall_s: float | None = None
    """Training wall time at the last checkpoint (the logs' wall_s runs on across a resume)."""
    best_score: float | None = None
    """Success minus collision rate of the best periodic evaluation so far (best.pt)."""
    best_step: int | None = None
    checkpoint_step: int | None = None
    """The step of the last checkpoint."""

    def to_dict(self) -> dict:
        return {k: v for k, v in dataclasses.asdict(self).items() if v is not None}

    @classmethod
    def from_dict(cls, d: dict) -> Counters:
        return cls(**{k: d[k] for k in d if k in cls.__dataclass_fields__})


@dataclass
class LoopState:
    """Everything the loop carries from step to step besides the networks and the replay."""

    counters: Counters
    update_debt: float = 0.0
    """Updates earned by the steps (`updates_per_step` each) and not yet made."""
    pending_obs: list[np.ndarray] = field(default_factory=list)
    """Observations not yet folded into the normalizer's statistics."""
    recent: deque = field(default_factory=lambda: deque(maxlen=RECENT_EPISODES))
    """Success of the learner's own recent episodes (not the demonstrations')."""
    t0: float = 0.0
    """perf_counter at the (virtual) start of training: now - t0 is the run's wall time."""
    last_report: float = 0.0


@dataclass
class Episode:
    """The episode in progress."""

    obs: np.ndarray
    demo: ScriptedReach | None
    """The scripted reach while demonstrations last."""
    trace: EpisodeTrace | None
    """Its transitions for the hindsight copies (with `her_k`)."""
    ret: float = 0.0
    length: int = 0


@dataclass
class Run:
    """What a run is built from: its config, environment, agent, buffers and logs."""

    cfg: TrainConfig
    out: Path
    env: object
    task_config: TaskConfig
    eval_task: TaskConfig
    """Validation scores with the standard reward."""
    agent: DDPGAgent | DQNAgent
    replay: UniformReplay
    demos: UniformReplay | None
    """The demonstrations kept apart for the behaviour-cloning term (with `demo_bc_weight`)."""
    revisits: FailureRevisits | None
    window: NStepWindow
    rng: np.random.Generator
    logs: RunLogs
    progress: Progress | None


def train(
    cfg: TrainConfig, resume: bool = False, progress: Progress | None = None, extend_to: int | None = None
) -> Path:
    """Train and return the run folder. `extend_to` (with `resume`) raises the run's step budget: a
    finished or killed run trains on to that many steps, everything else as recorded; PER's beta then
    anneals to 1 over the new budget, as a run started with it would have. (A run ends mid-episode, so
    the extension starts a new episode where that one was cut off: not a retrace of a run given the
    larger budget.) `cfg` is taken as given: the command applies a preset before the config file and
    the flags (`tools.train_cmd.parse_train_options`); in code, `apply_preset(TrainConfig(preset="paper"))`."""
    cfg, ckpt, counters = _start(validate(with_family_defaults(cfg)), resume, extend_to)
    run = _build(cfg, ckpt, counters, progress)
    loop = _loop_state(ckpt, counters)
    ts = run.env.reset()
    ep = _new_episode(run, loop, ts)
    if ckpt is None:
        loop.pending_obs.append(ep.obs)
    while loop.counters.global_step < cfg.total_steps:
        step = loop.counters.global_step
        action = _act(run, ep, step)
        ts = _store(run, loop, ep, action)
        if ts.last():
            _end_episode(run, loop, ep, Outcome(int(ts.observation["outcome"])))
        _learn(run, loop, step)
        if ts.last():
            _maybe_checkpoint(run, loop)
            ts = run.env.reset()
            ep = _new_episode(run, loop, ts)
        _report(run, loop)
    return _finish(run, loop)


# -- start and build ---------------------------------------------------------------------------
def _start(cfg: TrainConfig, resume: bool, extend_to: int | None) -> tuple[TrainConfig, dict | None, Counters]:
    """The config to run (a resumed run's recorded one), its checkpoint and counters; config.json."""
    out = Path(cfg.out)
    ckpt, counters, extended_from = None, Counters(), None
    if resume:
        remove_stale_temporaries(out)  # a kill during a write leaves one; the renamed files are whole
        ckpt = load_checkpoint(out / "checkpoint.pt")
        cfg = from_jsonable(ckpt["config"])
        counters = Counters.from_dict(ckpt["counters"])
        if extend_to is not None:
            if extend_to <= counters.global_step or extend_to < cfg.total_steps:
                raise ConfigError(
                    f"--total-steps {extend_to:,} would not extend {out}: it has run {counters.global_step:,} "
                    f"of {cfg.total_steps:,} steps"
                )
            extended_from = cfg.total_steps
            cfg = dataclasses.replace(cfg, total_steps=extend_to)
    elif extend_to is not None:
        raise ConfigError("extend_to is for resuming a run")
    out.mkdir(parents=True, exist_ok=True)
    write_run_config(out, cfg, resume, extended_from)
    return cfg, ckpt, counters


def _build(cfg: TrainConfig, ckpt: dict | None, counters: Counters, progress: Progress | None) -> Run:
    """Seeds, environment, agent, replay and logs; a resumed run's state put back."""
    torch.manual_seed(cfg.seed)
    torch.set_num_threads(cfg.torch_threads)
    rng = np.random.default_rng(cfg.seed)
    env = make_env(training_source_for(cfg), task_config_for(cfg), seed=cfg.seed)
    agent = make_agent(cfg)
    prioritized = cfg.algo == "per-ddpg"
    replay = make_replay(
        "prioritized" if prioritized else "uniform",
        cfg.buffer_size,
        LAYOUT.size,
        N_JOINTS,
        **({"alpha": cfg.per_alpha, "beta0": cfg.per_beta0, "eps": cfg.per_eps} if prioritized else {}),
    )
    # Room for the last demonstration episode, which may run past demo_steps.
    demos = make_replay("uniform", cfg.demo_steps + 250, LAYOUT.size, N_JOINTS) if uses_demos(cfg) else None
    if ckpt is not None:
        for k, m in agent.modules().items():
            m.load_state_dict(ckpt["modules"][k])
        for k, o in agent.optimizers().items():
            o.load_state_dict(ckpt["optimizers"][k])
        agent.n_updates = counters.updates  # DDPG's delayed actor updates keep their phase
        replay.load_state(ckpt["replay"])
        if demos is not None and ckpt.get("demos") is not None:
            demos.load_state(ckpt["demos"])
        restore_rng(ckpt["rng"], rng, env.task.streams())
        if ckpt.get("loop"):
            env.task.source.load_state(json.loads(ckpt["loop"]["episode_source"]))
    source = env.task.source
    return Run(
        cfg=cfg,
        out=Path(cfg.out),
        env=env,
        task_config=task_config_for(cfg),
        eval_task=evaluation_task_for(cfg),
        agent=agent,
        replay=replay,
        demos=demos,
        revisits=source if isinstance(source, FailureRevisits) else None,
        window=NStepWindow(cfg.n_step, cfg.gamma),  # empty between episodes
        rng=rng,
        logs=RunLogs(Path(cfg.out), ckpt is not None, counters.episode),
        progress=progress,
    )


def _loop_state(ckpt: dict | None, counters: Counters) -> LoopState:
    loop = LoopState(counters, t0=time.perf_counter() - (counters.wall_s or 0.0))
    if ckpt is not None and ckpt.get("loop"):
        saved = ckpt["loop"]
        loop.update_debt = float(saved["update_debt"])
        loop.pending_obs = list(saved["pending_obs"].numpy())
        loop.recent.extend(saved["recent"])
    return loop


def _new_episode(run: Run, loop: LoopState, ts) -> Episode:
    """The episode `ts` starts, with the scripted reach while demonstrations last (never for DQN)."""
    demo = None
    if run.cfg.algo != "dqn" and loop.counters.global_step < run.cfg.demo_steps:
        demo = ScriptedReach(run.env.task.scenario, run.env.task.episode, seed=loop.counters.episode)
        demo = demo if demo.has_goal else None
    trace = EpisodeTrace() if run.cfg.her_k > 0 else None
    return Episode(ts.observation["observation"], demo, trace)


# -- one step ------------------------------------------------------------------------------------
def _act(run: Run, ep: Episode, step: int) -> np.ndarray:
    """The demonstration with the agent's own exploration noise (held to the actor's cap in this
    state), a warm-up action, or the exploring actor's."""
    cfg, agent, rng = run.cfg, run.agent, run.rng
    if ep.demo is not None:
        return agent.explore(ep.obs, ep.demo(ep.obs), rng)
    if step < cfg.learning_starts and cfg.algo == "dqn":
        return agent.q.actions[rng.integers(agent.n_actions)].numpy().copy()
    if step < cfg.learning_starts:
        return rng.uniform(-1, 1, N_JOINTS)
    return agent.act(ep.obs, rng, explore=True)


def _store(run: Run, loop: LoopState, ep: Episode, action: np.ndarray):
    """Step the environment; the transition into the n-step window (and so the replay), the hindsight
    trace and the demonstrations; the observation toward the normalizer's statistics."""
    task = run.env.task
    tip_before = task.clearances.tip_xyz_m.copy()
    ts = run.env.step(action)
    next_obs = ts.observation["observation"]
    outcome = Outcome(int(ts.observation["outcome"]))
    terminated = outcome in (Outcome.SUCCESS, Outcome.COLLISION, Outcome.CLEARANCE)
    for row in run.window.push(ep.obs, action, ts.reward, next_obs, terminated):
        run.replay.add(*row)
    if ts.last():
        for row in run.window.flush():  # a time limit: what is left, bootstrapped where it stops
            run.replay.add(*row)
    if ep.trace is not None:
        success = outcome == Outcome.SUCCESS
        ep.trace.add(
            ep.obs, action, ts.reward, next_obs, terminated, success, tip_before, task.clearances.tip_xyz_m.copy()
        )
    if ep.demo is not None and run.demos is not None:
        run.demos.add(ep.obs, action, ts.reward, next_obs, float(terminated))
    loop.pending_obs.append(next_obs)
    if len(loop.pending_obs) == OBSERVE_BATCH:
        run.agent.observe(np.stack(loop.pending_obs))
        loop.pending_obs.clear()
    ep.ret += ts.reward
    ep.length += 1
    loop.counters.global_step += 1
    ep.obs = next_obs
    return ts


def _end_episode(run: Run, loop: LoopState, ep: Episode, outcome: Outcome) -> None:
    """The episode's hindsight copies, its row in progress.csv and, when due, the periodic evaluation
    (best.pt keeps the best of them)."""
    cfg, counters, logs, task = run.cfg, loop.counters, run.logs, run.env.task
    counters.episode += 1
    if ep.trace is not None:
        rc = run.task_config.reward
        extra = relabel(
            ep.trace,
            cfg.her_k,
            run.rng,
            rc.progress,
            rc.success,
            run.task_config.success_tolerance_m,
            task.episode.target_xyz,
            cfg.n_step,
            cfg.gamma,
        )
        for row in zip(extra.obs, extra.action, extra.reward, extra.next_obs, extra.done, extra.steps):
            run.replay.add(*row)
    if ep.demo is None:  # the progress bar's success rate is the learner's own
        loop.recent.append(outcome == Outcome.SUCCESS)
    if run.revisits is not None:  # a demonstration's failure is the script's, not the learner's
        run.revisits.record(None if ep.demo is not None else outcome == Outcome.SUCCESS)
        if counters.episode % 100 == 0:
            logs.tb.add_scalar("train/revisit_pool", len(run.revisits), counters.global_step)
            logs.tb.add_scalar("train/revisits", run.revisits.revisits, counters.global_step)
    wall = time.perf_counter() - loop.t0
    logs.row(
        "progress",
        [
            counters.episode,
            counters.global_step,
            f"{ep.ret:.4f}",
            outcome.name.lower(),
            task.episode.region,
            ep.length,
            f"{wall:.1f}",
            int(ep.demo is not None),
        ],
    )
    logs.tb.add_scalar("train/return", ep.ret, counters.global_step)
    logs.tb.add_scalar("train/success_50", float(np.mean(loop.recent)) if loop.recent else 0.0, counters.global_step)
    if counters.episode % cfg.eval_every_episodes == 0:
        summary = evaluate_now(cfg, run.agent, run.eval_task, counters, logs, loop.t0, run.progress)
        # Keep the best policy on the validation set (eval_seed; the final evaluation draws other
        # seeds): the policy's success swings between evaluations.
        score = summary["success_rate"] - summary["collision_rate"]
        if score > (-math.inf if counters.best_score is None else counters.best_score):
            counters.best_score, counters.best_step = score, counters.global_step
            _checkpoint(run, loop, run.out / "best.pt", with_replay=False)


def _learn(run: Run, loop: LoopState, step: int) -> None:
    """The updates this step has earned, once learning has started; PER's beta follows the run."""
    cfg, counters = run.cfg, loop.counters
    if counters.global_step < cfg.learning_starts:
        return
    loop.update_debt += cfg.updates_per_step
    while loop.update_debt >= 1.0:
        batch = run.replay.sample(cfg.batch_size, run.rng)
        if run.demos is not None and len(run.demos):
            stats, td = run.agent.update(batch, run.demos.sample(cfg.demo_batch_size, run.rng))
        else:
            stats, td = run.agent.update(batch)
        run.replay.update_priorities(batch.indices, td)
        counters.updates += 1
        loop.update_debt -= 1.0
        if counters.updates % 1000 == 0:
            for k, v in stats.items():
                run.logs.tb.add_scalar(f"loss/{k}", v, counters.global_step)
            if not all(math.isfinite(v) for v in stats.values()):
                run.logs.close()
                raise FloatingPointError(f"non-finite training statistics at step {step}: {stats}")
    run.replay.advance(counters.global_step / cfg.total_steps)


def _report(run: Run, loop: LoopState) -> None:
    now = time.perf_counter()
    if run.progress and now - loop.last_report > 1.0:
        loop.last_report = now
        run.progress(
            {
                **loop.counters.to_dict(),
                "total_steps": run.cfg.total_steps,
                "sps": loop.counters.global_step / (now - loop.t0 + 1e-9),
                "success_50": float(np.mean(loop.recent)) if loop.recent else 0.0,
            }
        )


# -- checkpoints and the end ---------------------------------------------------------------------
def _maybe_checkpoint(run: Run, loop: LoopState) -> None:
    """Between episodes, after this step's updates: all a resumed run needs is in the file."""
    counters = loop.counters
    if counters.global_step - (counters.checkpoint_step or 0) >= run.cfg.checkpoint_every_steps:
        counters.checkpoint_step = counters.global_step
        _checkpoint(run, loop, run.out / "checkpoint.pt", with_replay=True)
        _checkpoint(run, loop, snapshot_path(run.out, counters.global_step), with_replay=False)


def _checkpoint(run: Run, loop: LoopState, path: Path, with_replay: bool) -> None:
    loop.counters.wall_s = time.perf_counter() - loop.t0
    save_checkpoint(
        path,
        config=to_jsonable(run.cfg),
        counters=loop.counters.to_dict(),
        modules=run.agent.modules(),
        optimizers=run.agent.optimizers() if with_replay else {},
        replay=run.replay.state() if with_replay else None,
        demos=run.demos.state() if with_replay and run.demos is not None else None,
        rng=rng_state(run.rng, run.env.task.streams()),
        loop={
            "update_debt": loop.update_debt,
            "pending_obs": torch.from_numpy(np.array(loop.pending_obs).reshape(-1, LAYOUT.size)),
            "recent": [bool(r) for r in loop.recent],
            "episode_source": json.dumps(run.env.task.source.state()),
        },
    )


def _finish(run: Run, loop: LoopState) -> Path:
    """The last checkpoint, final.pt, and policy.pt: final.pt or the selected snapshot."""
    cfg, out = run.cfg, run.out
    _checkpoint(run, loop, out / "checkpoint.pt", with_replay=True)
    _checkpoint(run, loop, out / "final.pt", with_replay=False)
    run.logs.close()
    if cfg.select_episodes > 0:
        pool = candidates(out, out / "final.pt", loop.counters.global_step, cfg.select_window)
        best = select_policy(out, pool, lambda path: validate_snapshot(cfg, path, run.eval_task), run.progress)
        if run.progress:
            run.progress({"selected": best})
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
    cfg: TrainConfig, agent, task_config: TaskConfig, counters: Counters, logs: RunLogs, t0: float, progress
) -> dict:
    """Deterministic policy on the fixed evaluation set (same episodes every time: eval_seed)."""
    recs = run_episodes(policy_fn(agent), episode_source_for(cfg), cfg.eval_episodes, task_config, cfg.eval_seed)
    s = summarize(recs)
    logs.row(
        "eval",
        [
            counters.episode,
            counters.global_step,
            s["success_rate"],
            s["collision_rate"],
            s["incomplete_rate"],
            f"{s['mean_return']:.4f}",
            f"{s['min_clearance_m']:.4f}",
            f"{time.perf_counter() - t0:.1f}",
        ],
    )
    for k in ("success_rate", "collision_rate", "incomplete_rate", "mean_return"):
        logs.tb.add_scalar(f"eval/{k}", s[k], counters.global_step)
    if progress:
        progress({**counters.to_dict(), "eval": s})
    return s
