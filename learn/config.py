"""Training configuration: one dataclass, a docstring per field (they become `hotstick train --help`).

Two named presets: `paper` is the hyper-parameters Xie et al. report (DESIGN.md); `default` is this
project's recipe. docs/results.md's ablation table holds the measurements behind each default.
"""

from __future__ import annotations

import dataclasses
import tomllib
import typing
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

Algo = Literal["per-ddpg", "ddpg", "dqn"]
ALGOS: tuple[str, ...] = typing.get_args(Algo)


@dataclass
class TrainConfig:
    """`hotstick train`: PER-DDPG, DDPG or DQN on the live-line task."""

    algo: Algo = "per-ddpg"
    """per-ddpg: DDPG with prioritized replay; ddpg: uniform replay; dqn: discrete actions."""
    family: Literal["paper", "liveline"] = "paper"
    """Scenario family to train on."""
    mode: Literal["single", "random"] = "random"
    """single: one fixed target (the family's default scenario, episode 0); random: fresh targets and scenes."""
    start: Literal["ready", "stowed", "any"] = "ready"
    """The start envelope of the training episodes (`sim.families.StartEnvelope`; the artifact records it)."""
    seed: int = 0
    """Seeds torch, numpy and the task; the same seed gives the same losses on CPU."""
    out: Path = Path("runs/train")
    """Run folder: config, logs, checkpoints, evaluation."""
    preset: Literal["default", "paper"] = "default"
    """Hyper-parameter preset applied before any other option; `paper` is the paper's (`PAPER_PRESET`)."""
    jerk_limited: bool = True
    """Commands reach the joints through the safety layer's jerk-limited smoother (`TaskConfig.jerk_limited`)."""
    action_delay_steps: int = 0
    """Whole control steps (50 ms each) between the policy's output and the drives acting on it."""
    max_speed_fraction: float = 0.5
    """The actor's largest command as a fraction of each joint's speed limit, inside the network (DDPG)."""
    approach_slowdown_m: float = 0.2
    """Within this distance of the target (m) the actor's cap shrinks linearly to `approach_floor`; 0: off."""
    approach_floor: float = 0.2
    """The fraction of the cap left at the target itself (with `approach_slowdown_m`)."""
    clearance_slowdown_m: float = 0.2
    """Within this clearance of the nearest hazard (m) the actor's cap shrinks linearly to
    `clearance_floor` at contact or at the MAD (speed and separation monitoring); 0: off."""
    clearance_floor: float | None = None
    """The fraction of the cap left at zero clearance; None: the family's (`FAMILY_DEFAULTS`)."""
    total_steps: int | None = None
    """Environment steps to train for; None: the family's (`FAMILY_DEFAULTS`)."""
    learning_starts: int = 5_000
    """Steps of warm-up actions (demonstrations or uniformly random) before updates begin."""
    demo_steps: int = 20_000
    """Steps at the start driven by the scripted reach to an inverse-kinematics goal (`sim.scripted`),
    with exploration noise, as demonstrations in the replay (DDPGfD); DQN warms up at random."""
    demo_bc_weight: float = 0.0
    """Weight of a Q-filtered behaviour-cloning term toward the demonstrations, times mean |Q|; 0: off."""
    demo_batch_size: int = 64
    """Demonstration transitions per actor update for that term."""
    action_l2: float = 0.5
    """Weight of the actor's quadratic action penalty, mean over joints of (action / cap)^2; 0: off."""
    action_smoothness: float = 0.0
    """Weight of CAPS's temporal smoothness term, mean of ((pi(s) - pi(s')) / cap)^2; 0: off."""
    her_k: int = 2
    """Hindsight copies of each transition, relabelled with a point the tip reached later (`learn.hindsight`)."""
    n_step: int = 3
    """Rewards summed per replayed transition before bootstrapping with gamma^n (`learn.nstep`); 1: one-step."""
    collision_penalty: float = 30.0
    """Training reward: the one-off penalty on a contact or a clearance breach (`RewardConfig.collision`)."""
    near_clearance_penalty: float = 1.0
    """Training reward: the per-step penalty at full depth into the 0.1 m band beyond the MAD and obstacles."""
    line_contact_penalty: float = 1.0
    """Training reward: the per-step penalty while the tool touches its target conductor short of the target."""
    buffer_size: int = 1_000_000
    """Replay capacity in transitions (1e6 holds a whole run: about 1.2 GB of memory)."""
    batch_size: int = 128
    """Transitions per update."""
    updates_per_step: float = 0.5
    """Gradient updates per environment step (0.5: one every two steps)."""
    gamma: float = 0.98
    """Discount per 50 ms control step (0.98: a horizon of about 2.5 s)."""
    tau: float = 0.005
    """Soft target update rate."""
    deployed_actor: Literal["online", "target"] = "target"
    """The actor evaluation runs and `hotstick export` writes (DDPG): the online one or its Polyak average."""
    actor_lr: float = 3e-4
    """Actor learning rate."""
    critic_lr: float = 1e-3
    """Critic learning rate (and DQN's)."""
    hidden: tuple[int, ...] = (256, 256)
    """Hidden layer sizes of every network."""
    exploration_noise: float = 0.2
    """Std of the Gaussian noise on actions, per unit of the actor's cap (DDPG)."""
    twin_critics: bool = True
    """The TD target from the smaller of two target critics (TD3)."""
    critic_layer_norm: bool = False
    """A LayerNorm before each hidden ReLU of the critics; the actor, and so the export, is unchanged."""
    target_noise: float = 0.2
    """Std of the clipped noise on the target action (TD3's target policy smoothing); 0: off."""
    policy_delay: int = 2
    """Critic updates per actor update."""
    dqn_epsilon: float = 0.05
    """Epsilon-greedy exploration (DQN)."""
    per_alpha: float = 0.6
    """Priority exponent alpha of P(i) = p_i^alpha / sum p^alpha."""
    per_beta0: float = 0.4
    """Initial importance-sampling exponent, annealed linearly to 1 over the run."""
    per_eps: float = 1e-3
    """Added to |TD error| so no priority is zero."""
    revisit_failures: float = 0.0
    """Chance that a training episode replays one the learner failed before (`learn.revisit`); 0: off."""
    revisit_pool: int = 500
    """Failed episodes kept for revisits, the oldest dropped first."""
    revisit_tries: int = 3
    """Further failures after which a revisited episode leaves the pool (it also leaves on a success)."""
    near_hazard_starts: float = 0.0
    """Chance that a training episode's ready start is drawn again until its nearest hazard lies within
    `near_hazard_band_m` (`learn.near_hazard`); 0: off."""
    near_hazard_band_m: tuple[float, float] = (0.0, 0.1)
    """Distances of the nearest hazard to an arm link or the tool, low and high in metres, a redrawn
    start lies between (`learn.near_hazard.hazard_gap_m`)."""
    far_phase_targets: float = 0.0
    """Chance that a liveline training episode aimed at the phase nearest the base is drawn again, in
    the same scene, until its target lies on another phase (`learn.far_phase`); 0: off."""
    eval_every_episodes: int = 250
    """Evaluate the deterministic policy every this many training episodes."""
    eval_episodes: int = 30
    """Episodes per periodic evaluation (a fixed set, drawn once from `eval_seed`)."""
    eval_seed: int = 10_000
    """Seed of the periodic evaluation set (kept apart from training seeds)."""
    checkpoint_every_steps: int = 25_000
    """Steps between checkpoints (networks, optimizers, replay, RNG states, counters) and snapshots."""
    select_episodes: int = 0
    """Validation episodes on which the last `select_window` of snapshots compete for policy.pt; 0: the last network."""
    select_window: float = 0.5
    """The fraction of training, counted back from the end, whose snapshots are candidates."""
    select_seed: int = 20_000
    """Seed of the validation episodes of `select_episodes` (apart from training and evaluation seeds)."""
    torch_threads: int = 1
    """Intra-op threads for torch (1: the same losses for a seed on any machine)."""
    extra: dict[str, Any] = field(default_factory=dict)
    """Free-form notes recorded with the run (not used by training)."""


PAPER_PRESET: dict[str, Any] = {
    "twin_critics": False,
    "target_noise": 0.0,
    "policy_delay": 1,
    "buffer_size": 200_000,
    "batch_size": 64,
    "gamma": 0.99,
    "actor_lr": 1e-3,
    "critic_lr": 1e-3,
    "hidden": (500,),
    "dqn_epsilon": 0.05,
    "demo_steps": 0,
    "demo_bc_weight": 0.0,
    "her_k": 0,
    "action_l2": 0.0,
    "collision_penalty": 10.0,
    "near_clearance_penalty": 0.2,
    "deployed_actor": "online",
    "n_step": 1,
    "clearance_slowdown_m": 0.0,
    "line_contact_penalty": 0.0,
}


FAMILY_DEFAULTS: dict[str, dict[str, Any]] = {
    "paper": {"total_steps": 600_000, "clearance_floor": 0.2},
    "liveline": {"total_steps": 600_000, "clearance_floor": 0.2},
}
"""The options whose default depends on the family (None in TrainConfig until resolved)."""


def with_family_defaults(cfg: TrainConfig) -> TrainConfig:
    """`cfg` with each option left None set to its family's default (`FAMILY_DEFAULTS`). Resolved
    once, after the config file and the command line: a file's family may be overridden by a flag."""
    fill = {k: v for k, v in FAMILY_DEFAULTS.get(cfg.family, {}).items() if getattr(cfg, k) is None}
    return dataclasses.replace(cfg, **fill) if fill else cfg


def apply_preset(cfg: TrainConfig, given: typing.Iterable[str] = ()) -> TrainConfig:
    """`cfg` with its preset's values, except for the options named in `given` (set by a config file
    or a flag: the preset comes before any other option, so those win)."""
    if cfg.preset != "paper":
        return cfg
    kept = set(given)
    return dataclasses.replace(cfg, **{k: v for k, v in PAPER_PRESET.items() if k not in kept})


class ConfigError(ValueError):
    """A config file or override that names something TrainConfig does not have, or a bad value."""


TUPLE_FIELDS = {"hidden", "near_hazard_band_m"}
"""Fields a TOML or JSON file gives as lists."""


def load_config_file(path: Path, base: TrainConfig | None = None) -> TrainConfig:
    """TrainConfig from a TOML file: every key must be a field; unknown keys are refused by name."""
    return read_config_file(path, base)[0]


def read_config_file(path: Path, base: TrainConfig | None = None) -> tuple[TrainConfig, set[str]]:
    """`load_config_file`, and the keys the file names (which a preset must not overwrite)."""
    try:
        raw = tomllib.loads(Path(path).read_text(encoding="utf-8"))
    except OSError as exc:
        raise ConfigError(f"{path}: cannot read: {exc.strerror or exc}") from None
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{path}: not valid TOML: {exc}") from None
    names = {f.name for f in dataclasses.fields(TrainConfig)}
    unknown = sorted(set(raw) - names)
    if unknown:
        raise ConfigError(f"{path}: unknown key(s) {', '.join(unknown)}; valid keys: {', '.join(sorted(names))}")
    for key in TUPLE_FIELDS & set(raw):
        raw[key] = tuple(raw[key])
    if "out" in raw:
        raw["out"] = Path(raw["out"])
    return validate(dataclasses.replace(base or TrainConfig(), **raw)), set(raw)


def validate(cfg: TrainConfig) -> TrainConfig:
    """Refuse values that cannot train, naming the field."""
    for name, hint in typing.get_type_hints(TrainConfig).items():  # a TOML file can name any string
        allowed = typing.get_args(hint) if typing.get_origin(hint) is Literal else ()
        if allowed and getattr(cfg, name) not in allowed:
            raise ConfigError(f"{name} = {getattr(cfg, name)!r}: must be one of {', '.join(map(repr, allowed))}")
    for name in ("total_steps", "buffer_size", "batch_size", "eval_episodes", "checkpoint_every_steps"):
        if getattr(cfg, name) is not None and getattr(cfg, name) < 1:  # None: the family's, resolved later
            raise ConfigError(f"{name} = {getattr(cfg, name)}: must be at least 1")
    if not 0 < cfg.gamma < 1:
        raise ConfigError(f"gamma = {cfg.gamma}: must be in (0, 1)")
    if not 0 < cfg.tau <= 1:
        raise ConfigError(f"tau = {cfg.tau}: must be in (0, 1]")
    if cfg.demo_steps < 0:
        raise ConfigError(f"demo_steps = {cfg.demo_steps}: must be at least 0")
    if cfg.her_k < 0:
        raise ConfigError(f"her_k = {cfg.her_k}: must be at least 0")
    if cfg.n_step < 1:
        raise ConfigError(f"n_step = {cfg.n_step}: must be at least 1")
    if cfg.action_l2 < 0 or cfg.action_smoothness < 0:
        raise ConfigError(f"action_l2 and action_smoothness must be >= 0 ({cfg.action_l2}, {cfg.action_smoothness})")
    if min(cfg.collision_penalty, cfg.near_clearance_penalty, cfg.line_contact_penalty) < 0:
        raise ConfigError(
            "collision_penalty, near_clearance_penalty and line_contact_penalty must be >= 0 "
            f"({cfg.collision_penalty}, {cfg.near_clearance_penalty}, {cfg.line_contact_penalty})"
        )
    if cfg.demo_bc_weight < 0 or cfg.demo_batch_size < 1:
        raise ConfigError(
            f"demo_bc_weight must be >= 0 and demo_batch_size >= 1 ({cfg.demo_bc_weight}, {cfg.demo_batch_size})"
        )
    if not 0 < cfg.max_speed_fraction <= 1:
        raise ConfigError(f"max_speed_fraction = {cfg.max_speed_fraction}: must be in (0, 1]")
    floor = 1.0 if cfg.clearance_floor is None else cfg.clearance_floor  # None: the family's
    if cfg.clearance_slowdown_m < 0 or not 0 < floor <= 1:
        raise ConfigError(
            "clearance_slowdown_m must be >= 0 and clearance_floor in (0, 1] "
            f"({cfg.clearance_slowdown_m}, {cfg.clearance_floor})"
        )
    if not 0 <= cfg.revisit_failures < 1 or cfg.revisit_pool < 1 or cfg.revisit_tries < 1:
        raise ConfigError(
            "revisit_failures must be in [0, 1), revisit_pool and revisit_tries at least 1 "
            f"({cfg.revisit_failures}, {cfg.revisit_pool}, {cfg.revisit_tries})"
        )
    if cfg.revisit_failures > 0 and cfg.mode != "random":
        raise ConfigError(f"revisit_failures = {cfg.revisit_failures}: revisits are for --mode random, not {cfg.mode}")
    band = tuple(cfg.near_hazard_band_m)
    if not 0 <= cfg.near_hazard_starts <= 1 or len(band) != 2 or not 0 <= band[0] < band[1]:
        raise ConfigError(
            "near_hazard_starts must be in [0, 1] and near_hazard_band_m a low and a high with 0 <= low < high "
            f"({cfg.near_hazard_starts}, {cfg.near_hazard_band_m})"
        )
    if cfg.near_hazard_starts > 0 and (cfg.mode != "random" or cfg.start != "ready"):
        raise ConfigError(
            f"near_hazard_starts = {cfg.near_hazard_starts}: redraws ready starts of --mode random, "
            f"not --mode {cfg.mode} --start {cfg.start}"
        )
    if not 0 <= cfg.far_phase_targets <= 1:
        raise ConfigError(f"far_phase_targets = {cfg.far_phase_targets}: must be in [0, 1]")
    if cfg.far_phase_targets > 0 and (cfg.family != "liveline" or cfg.mode != "random"):
        raise ConfigError(
            f"far_phase_targets = {cfg.far_phase_targets}: redraws targets of --family liveline --mode random, "
            f"not --family {cfg.family} --mode {cfg.mode}"
        )
    if cfg.approach_slowdown_m < 0 or not 0 < cfg.approach_floor <= 1:
        raise ConfigError(
            "approach_slowdown_m must be >= 0 and approach_floor in (0, 1] "
            f"({cfg.approach_slowdown_m}, {cfg.approach_floor})"
        )
    if cfg.action_delay_steps < 0:
        raise ConfigError(f"action_delay_steps = {cfg.action_delay_steps}: must be at least 0")
    if cfg.updates_per_step <= 0:
        raise ConfigError(f"updates_per_step = {cfg.updates_per_step}: must be positive")
    if not cfg.hidden or min(cfg.hidden) < 1:
        raise ConfigError(f"hidden = {cfg.hidden}: at least one layer of at least one unit")
    if cfg.select_episodes < 0 or not 0 < cfg.select_window <= 1:
        raise ConfigError(
            f"select_episodes must be >= 0 and select_window in (0, 1] ({cfg.select_episodes}, {cfg.select_window})"
        )
    if cfg.select_episodes and cfg.select_seed in (cfg.seed, cfg.eval_seed):
        raise ConfigError(f"select_seed = {cfg.select_seed}: must differ from seed and eval_seed")
    return cfg


def to_jsonable(cfg: TrainConfig) -> dict[str, Any]:
    d = dataclasses.asdict(cfg)
    d["out"] = str(d["out"])
    for key in TUPLE_FIELDS:
        d[key] = list(d[key])
    return d


BEFORE_THE_OPTION: dict[str, Any] = {
    "action_delay_steps": 1,
    "her_k": 0,
    "action_l2": 0.0,
    "action_smoothness": 0.0,
    "n_step": 1,
    "collision_penalty": 10.0,
    "near_clearance_penalty": 0.2,
    "line_contact_penalty": 0.0,
    "clearance_slowdown_m": 0.0,
    "select_episodes": 0,
    "deployed_actor": "online",
    "clearance_floor": 0.3,
}
"""What a run recorded before an option existed trained with: a resumed or evaluated run keeps it
instead of taking a default that changed since (the reward, hindsight and the command delay did)."""


def from_jsonable(d: dict[str, Any]) -> TrainConfig:
    """A recorded config; an option it does not name predates it and takes `BEFORE_THE_OPTION`'s value."""
    d = {**BEFORE_THE_OPTION, **d}
    d["out"] = Path(d["out"])
    for key in TUPLE_FIELDS & set(d):
        d[key] = tuple(d[key])
    return TrainConfig(**d)
