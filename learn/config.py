"""Training configuration: one dataclass, a docstring per field (they become `hotstick train --help`).

Two named presets: `paper` is the hyper-parameters Xie et al. report (DESIGN.md); `default` is what
trains best here within the time budget, and each difference says why.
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
    seed: int = 0
    """Seeds torch, numpy and the task; the same seed gives the same losses on CPU."""
    out: Path = Path("runs/train")
    """Run folder: config, logs, checkpoints, evaluation."""
    preset: Literal["default", "paper"] = "default"
    """Hyper-parameter preset applied before any other option."""
    jerk_limited: bool = True
    """Train with the controller's command path (`TaskConfig.jerk_limited`): the commands reach the
    joints through the jerk-limited smoother the safety layer uses. The policies shipped before this
    option were trained with the 50 ms acceleration clip alone; under the jerk limits the paper policy
    fell from 93 % to 22 % success on 60 episodes (70 % collisions). False restores that."""
    action_delay_steps: int = 0
    """Whole control steps between the policy's output and the drives acting on it
    (`SimToReal.action_delay_steps`). The controller applies a policy output in the cycle it is
    computed (a few ms), so 0 (the default since session 10) is the deployed command path; 1 (50 ms)
    is the task's own default and made the state non-Markov for a latency the arm does not have."""
    max_speed_fraction: float = 0.5
    """The largest command the learned policy gives, as a fraction of every joint's speed limit (inside
    the actor, so the export carries it; DDPG only, DQN has its own action set). Exploration noise and
    target noise scale with it. 0.5 (the default since session 10) is the scripted demonstrations' own
    speed: at 1.0 an early, saturated actor collided in most episodes, a jerk-limited stop from full
    speed taking ~0.7 m at the tool tip."""
    approach_slowdown_m: float = 0.2
    """Within this distance of the target the actor's largest command shrinks linearly with the
    distance, to `approach_floor` of `max_speed_fraction` at the target (inside the actor, so the
    export carries it; 0 turns it off). A tool closing on an energized conductor should slow down
    anyway, and a bang-bang actor at full speed moves the tip ~5 cm per step: it circles a 5 cm
    tolerance instead of entering it (session 7's paper run). 0.2 is what both shipped policies use."""
    approach_floor: float = 0.2
    """The fraction of the largest command left at the target itself (with `approach_slowdown_m`)."""
    clearance_slowdown_m: float = 0.2
    """Speed and separation inside the actor (as ISO/TS 15066 limits a robot's speed by its distance to
    a person): within this clearance of the nearest hazard the largest command shrinks linearly, to
    `clearance_floor` of the cap at contact (or at the MAD). The hazards are the observation's own:
    obstacles and the ground for the elbow onward and the tool, the MAD for the conductive arm. At half
    speed a jerk-limited stop of the shoulder takes ~0.2 m at the wrist, more than the 10 cm at which
    half the paper family's start poses sit from a post. 0.2 (default since session 17) with
    `n_step` 3: paper, 3 seeds, 84.5 -> 89.1 % success and 11.3 -> 6.4 % collision (session 15, last
    networks); liveline, seed 1, 84.5 -> 87.6 % and 14.1 -> 10.0 % (session 16). 0 turns it off."""
    clearance_floor: float | None = None
    """The fraction of the cap left at zero clearance (with `clearance_slowdown_m`); None: the
    family's (`FAMILY_DEFAULTS`: paper 0.2, liveline 0.3). Lower leaves a link closing on a post less
    speed to hit it with, and more episodes short of the target: paper, seed 1, with
    `revisit_failures` 0.3, 1,000 paired held-out episodes (session 20), 0.3 -> 0.2 -> 0.1 gave
    3.4 -> 1.6 -> 1.4 % collision and 2.0 -> 4.2 -> 5.3 % incomplete. Paper with 0.2 and no revisits,
    seeds 1-3 (session 21): 94.2 / 2.2 / 3.7 % at 400k steps, 95.7 / 1.6 / 2.7 % trained on to 600k;
    paper's default command (0.2, 600k steps), seeds 4-6: 96.4 / 1.5 / 2.0 % (session 22). Liveline
    has only been trained with 0.3."""
    total_steps: int | None = None
    """Environment steps to train for; None: the family's budget (`FAMILY_DEFAULTS`: paper 600k,
    liveline 400k), what fits its hour on this 2-core machine: paper's 600k took 53.0 min alone
    (session 22, seed 6, 189 steps/s), liveline's 400k 48.7 min alone (session 20, before session
    22's faster step). A second run on the other core costs each about a quarter; progress.csv's and
    eval.csv's wall_s show where a run stood when. `--resume RUN --total-steps N` trains a run on."""
    learning_starts: int = 5_000
    """Steps of warm-up actions (demonstrations or uniformly random) before updates begin."""
    demo_steps: int = 20_000
    """Steps at the start driven by the scripted joint-space reach to an inverse-kinematics goal
    (`sim.scripted`), with exploration noise, instead of uniformly random actions: demonstrations in the
    replay buffer as in DDPGfD (Vecerik et al. 2017). The scripted reach ignores obstacles (about two
    thirds of its episodes succeed), so the buffer holds both reaches and collisions from the first
    update; uniform random actions almost never reach a target. 0 in the paper preset; DQN (discrete
    actions) always warms up at random."""
    demo_bc_weight: float = 0.0
    """Weight of the Q-filtered behaviour-cloning term toward the demonstrations, times mean |Q|
    (TD3+BC's alpha = 2.5 is a weight of 0.4); the demonstrations are kept apart for the whole run.
    0 (default since session 17; every shipped paper policy trained without it) turns it
    off, and the demonstrations are then only the first `demo_steps` of the replay. Liveline, seed 1,
    with the 1M buffer: 92.5 / 6.6 / 0.9 % at 0.4, 93.9 / 5.8 / 0.3 % at 0 (1,000 held-out episodes)."""
    demo_batch_size: int = 64
    """Demonstration transitions per actor update for that term."""
    action_l2: float = 0.5
    """Weight of a quadratic penalty on the actor's output in its loss, mean over joints of
    (action / cap)^2 (the `action_l2` of OpenAI Baselines' DDPG+HER). Where the critic is indifferent
    to a joint (the wrist joints barely move the tip) an unpenalized actor saturates it: the session-10
    paper policy sent at least 90 % of the cap on 27-44 % of its joint commands, flipping sign from
    step to step, and 18 of its 21 collisions in 200 episodes were a spinning wrist hitting a post
    within 30 steps of the start. With 0.5 (default since session 11) the wrist joints' mean command fell
    from 0.30 to 0.10-0.15 of their speed limit (30 episodes); 0 turns it off."""
    action_smoothness: float = 0.0
    """Weight of the temporal smoothness term of CAPS (Mysore et al. 2021) in the actor's loss: mean
    over joints of ((pi(s) - pi(s')) / cap)^2 over the batch's transitions, against a command that
    changes sign every step (which the jerk-limited command path turns into no motion). 0 turns it off."""
    her_k: int = 2
    """Hindsight relabelled copies of each transition added at the end of its episode (`learn.hindsight`,
    the "future" strategy of Andrychowicz et al. 2017): the same step with a point the tip reached later
    in the episode as its target. The session-10 paper policies' incomplete episodes came within 5-9 cm
    of the 5 cm tolerance and left again; with 2 (default since session 11) the incomplete rate fell to
    about 1 % of training episodes. 0 turns it off; the buffer fills (1 + her_k) times as fast."""
    n_step: int = 3
    """Steps per replayed transition (`learn.nstep`): the critic's target sums this many rewards
    before it bootstraps with gamma^n, so a penalty reaches the states that led to it sooner; the
    hindsight copies are n-step under their own targets. 3 (default since session 17, with
    `clearance_slowdown_m`, which alone left 10 % of paper episodes short of the target); 1 is the
    one-step target of the paper."""
    collision_penalty: float = 30.0
    """Training reward: the one-off penalty on a contact or a clearance breach (the task's
    `RewardConfig.collision`, 10). With 30 and `near_clearance_penalty` 1.0 (default since session 12)
    three paper seeds went from 79.3 +- 1.4 / 16.3 +- 1.7 % success / collision to 84.5 +- 1.1 /
    11.3 +- 1.0 % on 1,000 held-out episodes; 50 and 2.0 (seed 2) cut collisions to 9.9 % but left
    16.7 % of the episodes hovering short of the target. Validation and evaluation always score with
    the task's standard reward, so returns compare across runs whatever a run trained with."""
    near_clearance_penalty: float = 1.0
    """Training reward: the per-step penalty at full depth into the 0.1 m band beyond the minimum
    approach distance and beyond obstacles (`RewardConfig.near_clearance`, 0.2), growing linearly
    from the band's edge: the dense signal that a link is closing on a post before it touches. At 1.0
    a step at full depth costs what 10 cm of progress toward the target earns."""
    line_contact_penalty: float = 1.0
    """Training reward: the per-step penalty while the tool touches its target conductor short of the
    target (`RewardConfig.line_contact`, 0). The task allows the contact; behind the safety layer
    the arm held by the line lags its setpoints and the layer stops it (tracking error). 1.0 (default
    since session 17) is what the liveline policies shipped since session 13 trained with; the paper
    family has no conductor, so it never applies there."""
    buffer_size: int = 1_000_000
    """Replay capacity in transitions. The paper's 2e5 (its preset) holds only the last ~67,000 steps
    of a run with two hindsight copies of each, so the rare collisions of a policy that mostly succeeds
    leave it within a few hundred episodes. 1e6 (default since session 17) keeps all of a 400k-step run
    (about 1.2 GB of memory, checkpoints of ~0.8 GB): paper, 3 seeds, 89.1 -> 93.1 % success and 6.4 ->
    3.3 % collision; liveline, seed 1, 87.6 -> 92.5 % and 10.0 -> 6.6 %."""
    batch_size: int = 128
    """Transitions per update. The paper uses 64; 128 gives steadier critic targets for ~1.6x the CPU time."""
    updates_per_step: float = 0.5
    """Gradient updates per environment step (0.5 = one every 2 steps): an update costs ~10 env steps of
    CPU here, so this halves wall time for a small loss in sample efficiency."""
    gamma: float = 0.98
    """Discount. The paper's 0.99 over 2000-step episodes; ours last 200 steps at 20 Hz, 0.98 ~ a 2.5 s horizon."""
    tau: float = 0.005
    """Soft target update rate."""
    deployed_actor: Literal["online", "target"] = "target"
    """The actor that evaluation runs and `hotstick export` writes (DDPG): `online`, the last iterate
    of training, or `target`, its Polyak average with `tau` (about the last 200 actor updates, 800
    environment steps). Training is the same either way. `target` (default since session 18): on the
    six networks of the current recipe, scored both ways on the same 1,000 held-out episodes, the
    target's success minus the online's was +1.7, +1.5, +1.0 points (paper seeds 1-3) and +0.4, -0.4,
    +1.7 (liveline seeds 1-3); three seeds, online against target, paper 93.1 / 3.3 / 3.5 % and
    94.5 / 3.2 / 2.2 %, liveline 93.3 / 5.7 / 1.0 % and 93.9 / 5.1 / 1.0 % (success / collision /
    incomplete); liveline seed 4, trained since, +1.0. A run recorded before the option (and the paper
    preset) deploys its online actor; `hotstick eval|export --actor` takes either of any run."""
    actor_lr: float = 3e-4
    """Actor learning rate (the paper's 1e-3 oscillates here; 3e-4 is DDPG's common choice)."""
    critic_lr: float = 1e-3
    """Critic learning rate (and DQN's)."""
    hidden: tuple[int, ...] = (256, 256)
    """Hidden layer sizes. The paper: one layer of 500; two of 256 train faster on this observation."""
    exploration_noise: float = 0.2
    """Std of Gaussian noise on normalized actions (DDPG)."""
    twin_critics: bool = True
    """TD target from the smaller of two target critics (TD3's fix for overestimation: plain DDPG's critic
    diverged on this task). The paper preset turns it off."""
    critic_layer_norm: bool = False
    """A LayerNorm before each hidden ReLU of the critics (as RLPD, Ball et al. 2023): it bounds how
    far a critic's values can run away on actions the buffer never holds. The actor, and so the
    export, is unchanged."""
    target_noise: float = 0.2
    """Std of clipped noise on the target action (target policy smoothing); 0 in the paper preset."""
    policy_delay: int = 2
    """Critic updates per actor update; 1 in the paper preset."""
    dqn_epsilon: float = 0.05
    """Epsilon-greedy exploration (DQN; the paper's 0.05)."""
    per_alpha: float = 0.6
    """Priority exponent alpha of P(i) = p_i^alpha / sum p^alpha."""
    per_beta0: float = 0.4
    """Initial importance-sampling exponent, annealed linearly to 1 over the run."""
    per_eps: float = 1e-3
    """Added to |TD error| so no priority is zero."""
    revisit_failures: float = 0.0
    """Chance that a training episode replays one the learner failed before (same scene, target and
    start pose) instead of a fresh draw (`learn.revisit`, random mode only): a curriculum that spends
    more of the run where the policy fails. 0 (the default) draws every episode fresh."""
    revisit_pool: int = 500
    """Failed episodes kept for revisits, the oldest dropped first (with `revisit_failures`)."""
    revisit_tries: int = 3
    """Further failures after which a revisited episode leaves the pool (it also leaves on a success)."""
    eval_every_episodes: int = 250
    """Evaluate the deterministic policy every this many training episodes."""
    eval_episodes: int = 30
    """Episodes per periodic evaluation (a fixed set, drawn once from eval_seed)."""
    eval_seed: int = 10_000
    """Seed of the periodic evaluation set (kept apart from training seeds)."""
    checkpoint_every_steps: int = 25_000
    """Write a checkpoint (networks, optimizers, buffer, RNG states, counters) this often, and a
    snapshot of the networks alone (`snapshots/`, ~2 MB) for `select_episodes`."""
    select_episodes: int = 0
    """At the end of the run, score the snapshots of the last `select_window` of training and the
    final network on this many validation episodes (`select_seed`) and make the best (success minus
    collision rate) policy.pt (`learn.selection`); final.pt keeps the last network either way.
    0: policy.pt is the last network."""
    select_window: float = 0.5
    """The fraction of training, counted back from the end, whose snapshots are candidates."""
    select_seed: int = 20_000
    """Seed of the validation episodes for `select_episodes`: apart from training seeds, `eval_seed`
    and the held-out seed (30000) the reported figures use."""
    torch_threads: int = 1
    """Intra-op threads for torch. On this idle 2-core machine 2 threads make an update 1.30x faster
    (6.96 against 5.36 ms, `tools/bench_update.py`, session 22), and updates are three quarters of a
    training step; but they give other floating-point results (the same seed would train differently
    on a machine with another core count), and two runs at once would share the cores. 1 keeps the
    losses of a seed the same everywhere and two runs (a sweep with `--jobs 2`) off each other's core."""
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
    "liveline": {"total_steps": 400_000, "clearance_floor": 0.3},
}
"""The options whose default depends on the family (None in TrainConfig until resolved): what each
family's default command was measured with (docs/results.md): paper's 600k at 0.2 gave 96.4 / 1.5 /
2.0 % over seeds 4-6 and took 53.0 min alone; liveline's 400k took 48.7 min alone, so its 600k would
not fit the hour, and it has not been trained with the lower floor."""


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
    if "hidden" in raw:
        raw["hidden"] = tuple(raw["hidden"])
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
    d["hidden"] = list(d["hidden"])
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
    d["hidden"] = tuple(d["hidden"])
    return TrainConfig(**d)
