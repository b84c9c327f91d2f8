"""`hotstick train` and `hotstick eval`: argument handling and a progress display around `learn`.

`train` reads `--config FILE.toml` first (unknown keys refused), then command-line options override
it; `--resume RUN` continues a killed run from its last checkpoint with its recorded config, and
`--resume RUN --total-steps N` trains a run on to a larger budget (no other option goes with it).
"""

from __future__ import annotations

import json
import sys
from pathlib import Path


def _pop_option(argv: list[str], name: str) -> tuple[str | None, list[str]]:
    out, value, i = [], None, 0
    while i < len(argv):
        a = argv[i]
        if a == name and i + 1 < len(argv):
            value, i = argv[i + 1], i + 2
            continue
        if a.startswith(name + "="):
            value = a.split("=", 1)[1]
        else:
            out.append(a)
        i += 1
    return value, out


def parse_train_options(argv: list[str], base=None, prog: str = "hotstick train", file_keys: set[str] = frozenset()):
    """`hotstick train` options over `base` (the defaults without it), validated: a TrainConfig, or
    ConfigError for a bad value (tyro exits for what it cannot parse). The preset comes first: its
    values go under `base` except for `file_keys` (what the config file set), and the flags are
    parsed over that; then each option left to the family takes the family's
    (`learn.config.with_family_defaults`)."""
    import dataclasses

    import tyro

    from learn.config import TrainConfig, apply_preset, validate, with_family_defaults

    base = base or TrainConfig()
    cfg = tyro.cli(TrainConfig, args=argv, default=base, prog=prog)
    if cfg.preset != "default":  # parse the flags again, over the preset's values
        layered = apply_preset(dataclasses.replace(base, preset=cfg.preset), given=file_keys)
        cfg = tyro.cli(TrainConfig, args=argv, default=layered, prog=prog)
    return validate(with_family_defaults(cfg))


def recorded_config(run: Path):
    """What a run to resume was started with, from its `config.json`, so the progress bar names its
    algorithm, family, seed and step budget (training itself reads the checkpoint's copy); the
    defaults, pointed at `run`, when the file is missing or unreadable: `train` then says what is wrong
    with the checkpoint."""
    import dataclasses

    from learn.config import TrainConfig, from_jsonable
    from learn.train import recorded_meta

    try:
        cfg = from_jsonable(recorded_meta(run)["config"])
    except (KeyError, TypeError, ValueError):
        return TrainConfig(out=run)
    return dataclasses.replace(cfg, out=run)


def _resume_options(run: Path, config_path: str | None, argv: list[str]):
    """`--resume RUN [--total-steps N]`: the run's recorded config (with the new budget, for the
    progress bar) and the budget to extend it to (None: the recorded one). Anything else would be
    silently ignored, as the checkpoint's config rules, so it is refused."""
    import dataclasses

    from learn.config import ConfigError

    total, rest = _pop_option(argv, "--total-steps")
    if config_path is not None or rest:
        given = " ".join(([f"--config {config_path}"] if config_path else []) + rest)
        raise ConfigError(
            f"--resume continues {run} with its recorded config; only --total-steps N may go with it, not: {given}"
        )
    if total is None:
        return recorded_config(run), None
    try:
        steps = int(total.replace("_", ""))
    except ValueError:
        raise ConfigError(f"--total-steps must be a whole number of steps, not {total!r}") from None
    return dataclasses.replace(recorded_config(run), total_steps=steps), steps


def train_main(argv: list[str]) -> int:
    from rich.console import Console
    from rich.progress import BarColumn, Progress, TextColumn, TimeElapsedColumn, TimeRemainingColumn

    from learn.checkpoint import CheckpointError
    from learn.config import ConfigError, TrainConfig, read_config_file
    from learn.train import train

    console = Console(stderr=True)
    config_path, argv = _pop_option(argv, "--config")
    resume, argv = _pop_option(argv, "--resume")
    extend_to = None
    try:
        if resume:
            cfg, extend_to = _resume_options(Path(resume), config_path, argv)
        else:
            base, file_keys = read_config_file(Path(config_path)) if config_path else (TrainConfig(), set())
            cfg = parse_train_options(argv, base, file_keys=file_keys)
    except ConfigError as exc:
        print(f"hotstick: {exc}", file=sys.stderr)
        return 2

    with Progress(
        TextColumn("[bold]{task.description}"),
        BarColumn(),
        TextColumn("{task.completed:,}/{task.total:,} steps"),
        TextColumn("{task.fields[info]}"),
        TimeElapsedColumn(),
        TimeRemainingColumn(),
        console=console,
    ) as bar:
        task = bar.add_task(f"{cfg.algo} {cfg.family}/{cfg.mode} seed {cfg.seed}", total=cfg.total_steps, info="")

        def progress(d: dict) -> None:
            if "selecting" in d:
                c = d["candidate"]
                bar.console.print(
                    f"select {d['selecting']}/{d['of']}: step {c.step:,} success {c.success_rate:.3f} "
                    f"collision {c.collision_rate:.3f} incomplete {c.incomplete_rate:.3f}"
                )
                return
            if "selected" in d:
                c = d["selected"]
                bar.console.print(f"policy.pt is the snapshot of step {c.step:,} ({c.path.name}; see selection.csv)")
                return
            if "eval" in d:
                e = d["eval"]
                bar.console.print(
                    f"eval @ episode {d['episode']:,} step {d['global_step']:,}: success {e['success_rate']:.2f} "
                    f"collision {e['collision_rate']:.2f} incomplete {e['incomplete_rate']:.2f} "
                    f"return {e['mean_return']:.2f}"
                )
                return
            bar.update(
                task,
                completed=d["global_step"],
                total=d["total_steps"],
                info=f"ep {d['episode']:,}  {d['sps']:.0f} steps/s  success(50) {d['success_50']:.2f}",
            )

        try:
            out = train(cfg, resume=bool(resume), progress=progress, extend_to=extend_to)
        except (CheckpointError, ConfigError, FloatingPointError) as exc:
            print(f"hotstick: {exc}", file=sys.stderr)
            return 2
    console.print(f"done: {out}/policy.pt, logs in {out}")
    return 0


def load_policy(path: Path, actor: str | None = None):
    """A checkpoint's deterministic policy: raw observation -> normalized action (`actor` overrides
    the run's deployed actor, as in `learn.train.load_agent`)."""
    import numpy as np

    from learn.train import load_agent

    agent, cfg, ck = load_agent(path, older_layout_ok=True, actor=actor)
    rng = np.random.default_rng(0)
    n = ck["layout"].size  # a policy of an older layout gets the fields it was trained on
    return (lambda obs: agent.act(obs[:n], rng, explore=False)), cfg


def _onnx_policy(path: Path):
    """An exported artifact as the task's policy (normalized actions), through `deploy.OnnxPolicy`
    with all its checks: the figures are those of the file a controller would run. A refused call
    (non-finite observation or output) holds still."""
    import numpy as np

    from core.robot import DQ_MAX_RAD_S, N_JOINTS
    from deploy.onnx_policy import OnnxPolicy, PolicyLoadError, PolicyStatus
    from learn.checkpoint import CheckpointError

    try:
        p = OnnxPolicy(path)
    except PolicyLoadError as exc:
        raise CheckpointError(str(exc)) from None
    zero = np.zeros(N_JOINTS)

    def act(obs):
        r = p.infer(np.asarray(obs, np.float32))
        return r.action_rad_s / DQ_MAX_RAD_S if r.status == PolicyStatus.OK else zero

    training = p.metadata.get("hotstick.training_config")
    return act, p.metadata.get("hotstick.algo", "onnx"), json.loads(training) if training else None


def _deployed_actor(algo: str, training_config: dict | None) -> str | None:
    """Which DDPG actor an artifact holds, from its training config (a config from before the option
    holds the online one); None for DQN or an artifact that does not say."""
    from learn.config import BEFORE_THE_OPTION

    if training_config is None or algo == "dqn":
        return None
    return training_config.get("deployed_actor", BEFORE_THE_OPTION["deployed_actor"])


def _task_of(training_config: dict | None):
    """The task a policy was trained on (its command-path options), for its evaluation; the default
    task for an artifact that does not say. An option a config does not name predates it: it takes
    the value training had then (`learn.config.BEFORE_THE_OPTION`), else its default."""
    from learn.config import TrainConfig, from_jsonable
    from learn.train import evaluation_task_for
    from sim.task import TaskConfig

    if training_config is None:
        return TaskConfig()
    known = {k: v for k, v in training_config.items() if k in TrainConfig.__dataclass_fields__}
    return evaluation_task_for(from_jsonable(known))


def eval_main(
    policy: Path,
    scenarios: str,
    episodes: int,
    seed: int,
    json_out: Path | None,
    quiet: bool,
    safety: bool = False,
    episode: int | None = None,
    actor: str | None = None,
) -> int:
    from rich.console import Console

    from core.io import atomic_write_text
    from learn.checkpoint import CheckpointError
    from learn.evaluate import markdown_table, run_episodes, summarize
    from learn.train import evaluation_task_for
    from sim.episodes import FamilyEpisodes, FixedEpisode, ListedEpisodes, default_scenario
    from sim.families import FAMILIES
    from tools.cli import _scenario_arg

    console = Console(stderr=True)
    try:
        if Path(policy).suffix == ".onnx":
            if actor is not None:
                raise CheckpointError(f"{policy}: an exported artifact holds one actor; --actor is for checkpoints")
            act, algo, training = _onnx_policy(policy)
            task = _task_of(training)
            deployed = _deployed_actor(algo, training)
        else:
            act, cfg = load_policy(policy, actor)
            algo = cfg.algo
            task = evaluation_task_for(cfg)
            deployed = cfg.deployed_actor if algo != "dqn" else None
    except CheckpointError as exc:
        print(f"hotstick: {exc}", file=sys.stderr)
        return 2
    if episode is not None:
        # One listed episode, every time (the single-target setting; a family name means its default scene).
        scenario = default_scenario(scenarios) if scenarios in FAMILIES else _scenario_arg(scenarios)
        try:
            source = FixedEpisode(scenario, episode)
        except ValueError as exc:
            print(f"hotstick: {exc}", file=sys.stderr)
            return 2
    else:
        source = FamilyEpisodes(scenarios) if scenarios in FAMILIES else ListedEpisodes(_scenario_arg(scenarios))
    if safety:
        from core.robot import DQ_MAX_RAD_S
        from tools.verify_safety import safe_evaluate

        recs = safe_evaluate(lambda obs: act(obs) * DQ_MAX_RAD_S, source, episodes, seed)
    else:
        with console.status("evaluating") as status:
            recs = run_episodes(
                act,
                source,
                episodes,
                task,
                seed,
                progress=None if quiet else lambda k: status.update(f"evaluating: {k}/{episodes}"),
            )
    s = summarize(recs)
    s.update({"policy": str(policy), "scenarios": scenarios, "seed": seed, "algo": algo, "safety": safety})
    s["actor"] = deployed  # which of a DDPG run's actors this was: online or its Polyak-averaged target
    s["episode"] = episode
    # The command path the policy was evaluated on (its training's): the layer, when on, drives it instead.
    s["action_delay_steps"] = None if safety else task.sim2real.action_delay_steps
    s["jerk_limited"] = task.jerk_limited
    if json_out:  # before the table: a reader that closes stdout early (`| head`) must not lose it
        atomic_write_text(json_out, json.dumps(s, indent=1))
    who = f"{algo} ({deployed} actor)" if deployed else algo
    print(markdown_table(s, f"{who} on {scenarios} (seed {seed}{', safety layer on' if safety else ''})"))
    return 0
