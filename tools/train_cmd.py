"""`hotstick train` and `hotstick eval`: argument handling and a progress display around `learn` and
`harness.evaluation`.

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


TRAIN_DESCRIPTION = (
    "Train a policy (PER-DDPG, DDPG or DQN) on a family's task. Also: --config FILE (a TOML file of these "
    "options, under the flags given here); --resume RUN [--total-steps N] (continue a run "
    "from its last checkpoint with its recorded config, or train it on to N steps)."
)


def parse_train_options(
    argv: list[str],
    base=None,
    prog: str = "hotstick train",
    file_keys: set[str] = frozenset(),
    description: str | None = None,
):
    """`hotstick train` options over `base` (the defaults without it), validated: a TrainConfig, or
    ConfigError for a bad value (tyro exits for what it cannot parse). The preset comes first: its
    values go under `base` except for `file_keys` (what the config file set), and the flags are
    parsed over that; then each option left to the family takes the family's
    (`learn.config.with_family_defaults`)."""
    import dataclasses

    import tyro

    from hotstick.learn.config import TrainConfig, apply_preset, validate, with_family_defaults

    base = base or TrainConfig()
    cfg = tyro.cli(TrainConfig, args=argv, default=base, prog=prog, description=description)
    if cfg.preset != "default":  # parse the flags again, over the preset's values
        layered = apply_preset(dataclasses.replace(base, preset=cfg.preset), given=file_keys)
        cfg = tyro.cli(TrainConfig, args=argv, default=layered, prog=prog, description=description)
    return validate(with_family_defaults(cfg))


def recorded_config(run: Path):
    """What a run to resume was started with, from its `config.json`, so the progress bar names its
    algorithm, family, seed and step budget (training itself reads the checkpoint's copy); the
    defaults, pointed at `run`, when the file is missing or unreadable: `train` then says what is wrong
    with the checkpoint."""
    import dataclasses

    from hotstick.learn.config import TrainConfig, from_jsonable
    from hotstick.learn.run_files import recorded_meta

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

    from hotstick.learn.config import ConfigError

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

    from hotstick.learn.checkpoint import CheckpointError
    from hotstick.learn.config import ConfigError, TrainConfig, read_config_file
    from hotstick.learn.train import train

    console = Console(stderr=True)
    config_path, argv = _pop_option(argv, "--config")
    resume, argv = _pop_option(argv, "--resume")
    extend_to = None
    try:
        if resume:
            cfg, extend_to = _resume_options(Path(resume), config_path, argv)
        else:
            base, file_keys = read_config_file(Path(config_path)) if config_path else (TrainConfig(), set())
            cfg = parse_train_options(argv, base, file_keys=file_keys, description=TRAIN_DESCRIPTION)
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
    start: str | None = None,
    backend=None,
) -> int:
    from rich.console import Console

    from hotstick.core.io import atomic_write_text
    from hotstick.harness.evaluation import describe, evaluate_policy
    from hotstick.learn.checkpoint import CheckpointError
    from hotstick.learn.evaluate import markdown_table

    console = Console(stderr=True)
    try:
        with console.status("evaluating") as status:
            s = evaluate_policy(
                policy,
                scenarios,
                episodes,
                seed,
                safety=safety,
                episode=episode,
                actor=actor,
                start=start,
                progress=None if quiet else lambda k: status.update(f"evaluating: {k}/{episodes}"),
                backend=backend,
                # Finished chunks beside the report: the same command again resumes a killed run.
                parts_dir=json_out.with_name(json_out.name + ".parts") if json_out else None,
            )
    except CheckpointError as exc:
        print(f"hotstick: {exc}", file=sys.stderr)
        return 2
    if json_out:  # before the table: a reader that closes stdout early (`| head`) must not lose it
        atomic_write_text(json_out, json.dumps(s, indent=1))
    print(markdown_table(s, describe(s)))
    return 0
