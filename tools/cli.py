"""`hotstick`: one command for every stage. Each subcommand is a config dataclass (a docstring per
field becomes its --help) with a `run()` that returns the exit status.

Bad input ends with a one-line message on stderr and exit status 2, never a traceback.
"""

from __future__ import annotations

import dataclasses
import json
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Annotated, ClassVar, Literal

import tyro

from hotstick.core.observation import NO_HAZARD_M
from hotstick.core.scenario import ScenarioError

EXIT_BAD_INPUT = 2


def _err(msg: str) -> int:
    print(f"hotstick: {msg}", file=sys.stderr)
    return EXIT_BAD_INPUT


def _backend(kind: str, address: str | None, workers: int, cpus_per_piece: float = 1.0):
    """The `harness.backend.Backend` of a command's --backend, --address and --workers; checked when run."""
    from hotstick.harness.backend import Backend

    return Backend(kind, address, workers, cpus_per_piece)


@dataclass
class ScenariosValidate:
    """Check scenario files against the format; say what is wrong and where."""

    files: tyro.conf.Positional[tuple[Path, ...]]
    """Scenario files (.json, .yaml)."""

    def run(self) -> int:
        from hotstick.core.scenario import load_scenario

        bad = 0
        for f in self.files:
            try:
                sc = load_scenario(f)
            except ScenarioError as exc:
                print(f"INVALID {exc}", file=sys.stderr)
                bad += 1
                continue
            print(
                f"ok {f}: '{sc.name}', {sc.voltage_kv:g} kV, clearance {sc.clearance_m:.2f} m, "
                f"{len(sc.conductors)} conductors, {len(sc.obstacles)} obstacles, {len(sc.episodes)} episodes"
            )
        return EXIT_BAD_INPUT if bad else 0


@dataclass
class ScenariosGenerate:
    """Write a scenario file: one scene of a family with N reachable episodes."""

    family: Literal["paper", "liveline"]
    """Which envelope to draw from."""
    out: Path
    """Where to write the JSON scenario."""
    seed: int = 0
    """Seed of the scene and its episodes."""
    n: int = 20
    """Number of episodes (each proven reachable with clearance)."""
    voltage_kv: float | None = None
    """Fix the voltage class (liveline: 10, 20 or 35); drawn from the envelope when not given."""
    start: Literal["ready", "stowed", "any"] = "ready"
    """The start envelope the episodes' arms start from (`hotstick scenarios envelope`)."""
    name: str | None = None
    """Scenario name (default: FAMILY-sSEED)."""
    generator: Literal["families", "independent"] = "families"
    """families: the envelopes' generator the policies train on (sim/families.py); independent: a
    second generator written from DESIGN.md's envelopes alone, with its own sampling
    (harness/independent_scenes.py; no --voltage-kv)."""

    def run(self) -> int:
        from hotstick.core.scenario import save_scenario
        from hotstick.harness import independent_scenes
        from hotstick.sim.families import generate

        if self.n < 1:
            return _err(f"--n {self.n}: at least one episode")
        if self.generator == "independent":
            if self.voltage_kv is not None:
                return _err("--voltage-kv: the independent generator draws the voltage class itself")
            sc = independent_scenes.generate(self.family, self.seed, self.n, self.start, self.name)
        else:
            sc = generate(self.family, self.seed, self.n, name=self.name, voltage_kv=self.voltage_kv, start=self.start)
        save_scenario(sc, self.out)
        print(
            f"wrote {self.out}: {self.family}, {sc.voltage_kv:g} kV, clearance {sc.clearance_m:.2f} m, "
            f"{len(sc.episodes)} episodes starting {self.start}"
        )
        return 0


@dataclass
class ScenariosList:
    """List the scenario files shipped with hotstick."""

    def run(self) -> int:
        from hotstick.core.scenario import load_scenario
        from hotstick.sim.episodes import shipped_scenarios

        for p in shipped_scenarios():
            sc = load_scenario(p)
            print(f"{p.stem:<16} {sc.voltage_kv:>5g} kV  {len(sc.episodes):>3} episodes  {p}")
        return 0


@dataclass
class ScenariosEnvelope:
    """Print a family's envelope (the ranges its scenes are drawn from) as JSON."""

    family: Literal["paper", "liveline"] = "liveline"

    def run(self) -> int:
        from hotstick.sim.families import envelope_dict

        print(json.dumps(envelope_dict(self.family), indent=1))
        return 0


@dataclass
class Scenarios:
    """Validate, generate and list scenario files."""

    cmd: (
        Annotated[ScenariosValidate, tyro.conf.subcommand("validate")]
        | Annotated[ScenariosGenerate, tyro.conf.subcommand("generate")]
        | Annotated[ScenariosList, tyro.conf.subcommand("list")]
        | Annotated[ScenariosEnvelope, tyro.conf.subcommand("envelope")]
    )

    def run(self) -> int:
        return self.cmd.run()


@dataclass
class Render:
    """Render an episode off-screen to .mp4 (video) or .png (still with the tip's trail)."""

    out: Path
    """Output file: .mp4, .gif or .png."""
    scenario: str = "liveline"
    """Scenario file, a shipped scenario name, or a family (paper, liveline)."""
    episode: int = 0
    """Index of the episode in the scenario's list."""
    policy: Literal["scripted", "hold"] = "scripted"
    """scripted: joint-space motion to an IK goal; hold: stand still."""
    camera: Literal["overview", "side", "front"] = "overview"
    width: int = 640
    height: int = 480
    seed: int = 0
    start: Literal["ready", "stowed", "any"] | None = None
    """Draw the episode's start again from this envelope (default: the scenario's own)."""

    def run(self) -> int:
        import numpy as np

        from hotstick.core.robot import N_JOINTS
        from hotstick.sim.episodes import FixedEpisode, scenario_from_arg, with_starts
        from hotstick.sim.render import render_episode
        from hotstick.sim.scripted import ScriptedReach
        from hotstick.sim.task import TaskConfig, make_env

        scenario = scenario_from_arg(self.scenario)
        if self.start is not None:
            scenario = with_starts(scenario, self.start, seed=self.seed)
        env = make_env(FixedEpisode(scenario, self.episode), TaskConfig(), seed=self.seed)

        def factory(task):
            if self.policy == "hold":
                return lambda obs: np.zeros(N_JOINTS)
            p = ScriptedReach(task.scenario, task.episode, seed=self.seed)
            if not p.has_goal:
                print("note: no inverse-kinematics goal found for this episode; the arm holds still")
            return p

        r = render_episode(env, factory, self.out, width=self.width, height=self.height, camera=self.camera)
        print(
            f"wrote {r.path}: {r.outcome.name.lower()} after {r.steps} steps, tip {r.final_tip_distance_m:.3f} m "
            f"from target, closest approach {_fmt_margin(r.min_conductor_margin_m)} beyond the MAD"
        )
        return 0


def _fmt_margin(m: float) -> str:
    return "n/a (none energized)" if m >= NO_HAZARD_M else f"{m:+.3f} m"


@dataclass
class Eval:
    """Evaluate a policy: success / collision / incomplete overall and per region, as the paper's tables."""

    policy: Path
    """A checkpoint (runs/NAME/policy.pt or checkpoint.pt) or an exported .onnx artifact."""
    scenarios: str = "paper"
    """A scenario file (its episodes, cycled), a family name (fresh scenes drawn with --seed), or
    independent:FAMILY (fresh scenes drawn by a second generator written from DESIGN.md's envelopes
    alone, harness/independent_scenes.py)."""
    episodes: int = 100
    seed: int = 20_000
    """Seed of the drawn episodes; keep it apart from training seeds."""
    json: Path | None = None
    """Also write the report as JSON."""
    safety: Literal["off", "on"] = "off"
    """on: the safety layer runs at the physics rate between the policy and the drives."""
    episode: int | None = None
    """Only this listed episode, every time (the single-target setting of `train --mode single`); with a
    family name, of the family's default scene."""
    actor: Literal["recorded", "online", "target"] = "recorded"
    """Which actor of a DDPG checkpoint runs: the one its run deploys (`deployed_actor` in its config),
    the online actor, or its Polyak-averaged target. Checkpoints only: an artifact holds one."""
    quiet: bool = False
    start: Literal["ready", "stowed", "any"] | None = None
    """Where the arm starts: for a family, its start envelope (default ready); for a scenario file,
    each episode's start drawn again from that envelope (default: the file's own starts)."""
    workers: int = 1
    """Local processes running chunks of episodes at once (1: one stream in this process); with
    --backend ray and no --address, more than 1 limits the Ray instance started here to that many CPUs."""
    backend: Literal["local", "ray"] = "local"
    """Where the work runs: this machine, or Ray tasks (a Ray instance started here, or --address's cluster)."""
    address: str | None = None
    """With --backend ray: a running cluster's head, HOST:PORT (`ray start --head` prints it)."""

    def run(self) -> int:
        from hotstick.tools.train_cmd import eval_main

        return eval_main(
            self.policy,
            self.scenarios,
            self.episodes,
            self.seed,
            self.json,
            self.quiet,
            safety=self.safety == "on",
            episode=self.episode,
            actor=None if self.actor == "recorded" else self.actor,
            start=self.start,
            backend=_backend(self.backend, self.address, self.workers),
        )


@dataclass
class Sweep:
    """Train algorithms x seeds in parallel, evaluate each, write tables (mean ± std) and learning curves."""

    out: Path
    """Folder of the sweep: one run folder per algorithm and seed, sweep.md, sweep.json, reward.png, success.png."""
    algos: tuple[str, ...] = ("per-ddpg", "ddpg", "dqn")
    seeds: tuple[int, ...] = (1, 2, 3)
    family: Literal["paper", "liveline"] = "paper"
    mode: Literal["single", "random"] = "random"
    jobs: int = 2
    """Training processes at once (this machine has 2 cores)."""
    total_steps: int | None = None
    """Override the training length of every run."""
    train_options: str = ""
    """Further `hotstick train` options for every run, as one string, written with the "=":
    `--train-options="--n-step 1"`. Checked before any run starts."""
    eval_episodes: int = 1000
    eval_seed: int = 20_000
    """Evaluation episodes are drawn with this seed, apart from every training seed."""
    backend: Literal["local", "ray"] = "local"
    """Where the work runs: this machine, or Ray tasks (a Ray instance started here, or --address's cluster)."""
    address: str | None = None
    """With --backend ray: a running cluster's head, HOST:PORT (`ray start --head` prints it)."""
    cpus_per_run: float = 1.0
    """With --backend ray: the CPUs each training or evaluation run reserves."""

    def run(self) -> int:
        import shlex

        from hotstick.harness.sweep import sweep
        from hotstick.learn.config import ALGOS, ConfigError
        from hotstick.tools.train_cmd import parse_train_options

        bad = [a for a in self.algos if a not in ALGOS]
        if bad:
            return _err(f"--algos {' '.join(bad)}: must be among {', '.join(ALGOS)}")
        extra = ["--total-steps", str(self.total_steps)] if self.total_steps else []
        extra += shlex.split(self.train_options)
        try:  # the options every run gets, parsed and validated once here, not N times in the logs
            parse_train_options(extra, prog="hotstick sweep --train-options")
        except ConfigError as exc:
            return _err(f"--train-options: {exc}")
        except SystemExit:  # tyro has printed what it could not parse
            return _err(f"--train-options {self.train_options!r}: not options of hotstick train")
        return sweep(
            list(self.algos),
            list(self.seeds),
            self.family,
            self.mode,
            self.out,
            self.jobs,
            extra,
            self.eval_episodes,
            self.eval_seed,
            backend=_backend(self.backend, self.address, self.jobs, self.cpus_per_run),
        )


@dataclass
class Export:
    """Export a checkpoint's policy to ONNX (rad/s out, scaling inside), proven against PyTorch first."""

    checkpoint: Path
    """A run folder (its policy.pt) or a checkpoint file."""
    out: Path
    """The .onnx file to write (atomically; nothing is written if the export is refused)."""
    parity_observations: int = 10_000
    """Observations recorded from the task for the parity check (edge cases are added)."""
    actor: Literal["recorded", "online", "target"] = "recorded"
    """Which actor of a DDPG checkpoint the artifact carries: the one its run deploys, the online actor,
    or its Polyak-averaged target (the metadata's training config says which)."""

    def run(self) -> int:
        from hotstick.learn.checkpoint import CheckpointError
        from hotstick.learn.export import ExportError, export_checkpoint

        ck = self.checkpoint / "policy.pt" if self.checkpoint.is_dir() else self.checkpoint
        try:
            actor = None if self.actor == "recorded" else self.actor
            r = export_checkpoint(ck, self.out, n_parity=self.parity_observations, actor=actor)
        except (CheckpointError, ExportError) as exc:
            return _err(str(exc))
        print(
            f"wrote {r.path} ({r.size_bytes / 1024:.0f} KiB): parity over {r.n_parity} observations, "
            f"max |onnx - torch| = {r.max_abs_diff_rad_s:.2e} rad/s; weights sha256 {r.weights_sha256[:16]}..."
        )
        return 0


@dataclass
class VerifySafety:
    """Adversarial policies against the safety layer in MuJoCo; every physics step is checked."""

    episodes: int = 200
    scenarios: tuple[Literal["paper", "liveline"], ...] = ("paper", "liveline")
    """Families whose envelopes the scenes are drawn from (split evenly)."""
    starts: tuple[Literal["ready", "stowed", "any"], ...] = ("ready",)
    """Start envelopes the arms start from (split evenly); the trained policy starts with its transfer."""
    seed: int = 0
    duration_s: float = 2.0
    """Length of each episode."""
    policy: Path | None = None
    """Also run a trained policy (ONNX) through the layer."""
    json: Path | None = None
    """Report file. Finished chunks of episodes are kept beside it (REPORT.parts/): the same command
    run again resumes a killed verification, and a larger --episodes extends a finished one."""
    workers: int = 1
    """Processes running chunks of episodes in parallel; with --backend ray and no --address, more
    than 1 limits the Ray instance started here to that many CPUs."""
    backend: Literal["local", "ray"] = "local"
    """Where the work runs: this machine, or Ray tasks (a Ray instance started here, or --address's cluster)."""
    address: str | None = None
    """With --backend ray: a running cluster's head, HOST:PORT (`ray start --head` prints it)."""
    replay: str | None = None
    """CHUNK:EPISODE: run that one episode again, as the verification with these --scenarios, --seed,
    --duration-s and --policy ran it (a report's failed_episodes name them), and print what happened."""
    trace: Path | None = None
    """With --replay: also write the episode's trace per physics step as CSV."""

    def run(self) -> int:
        from hotstick.tools.verify_cmd import replay_main, verify_main

        if self.replay is not None:
            return replay_main(
                self.replay, self.scenarios, self.seed, self.duration_s, self.policy, self.trace, self.starts
            )
        if self.trace is not None:
            print("error: --trace goes with --replay CHUNK:EPISODE", file=sys.stderr)
            return 2
        return verify_main(
            self.episodes,
            self.scenarios,
            self.seed,
            self.duration_s,
            self.policy,
            self.json,
            self.starts,
            _backend(self.backend, self.address, self.workers),
        )


@dataclass
class Hil:
    """The controller and the simulated CiA 402 arm on one virtual CAN bus; a report and plots."""

    policy: Path | None = None
    """The ONNX policy artifact (default: the shipped liveline policy)."""
    out: Path = Path("runs/hil/latest")
    scenario: str = "liveline"
    episodes: tuple[int, ...] = (0,)
    """Episode indices of the scenario to run."""
    all_episodes: bool = False
    """Run every episode the scenario file lists (instead of --episodes)."""
    duration_s: float | None = None
    """Simulated seconds per episode at most (it also ends at the target or at a completed stop);
    default 10 s from the ready envelope, 30 s from any other start (its transfer first)."""
    cycle_hz: float = 100.0
    """Control cycle rate, Hz (classic CAN at 1 Mbit/s carries up to 250 Hz, CAN FD 500 Hz; docs/hil.md)."""
    can_fd: bool = False
    """CAN FD (CANopen FD): the commands in FD frames and one 16-byte feedback frame per drive, the
    data phase at --data-bitrate. Default: classic CAN."""
    bitrate: int = 1_000_000
    """Nominal (arbitration) bit rate, bit/s."""
    data_bitrate: int = 5_000_000
    """With --can-fd: the data phase's bit rate, bit/s."""
    mode: Literal["lockstep", "realtime"] = "lockstep"
    """lockstep: each SYNC advances the physics one cycle (reproducible, as fast as the machine goes);
    realtime: the physics runs on the wall clock and the controller on a fixed-rate schedule."""
    faults: Path | None = None
    """A fault plan (YAML) to inject; see harness/faults.py."""
    arm_process: Literal["auto", "on", "off"] = "auto"
    """Realtime: the simulated arm in its own process, on python-can's udp_multicast bus over loopback
    (one interpreter each, as on a real bus); off: both in this process on the virtual bus. auto: on
    in realtime without a fault plan (fault plans reach into the arm), off otherwise."""
    start: Literal["ready", "stowed", "any"] | None = None
    """Draw each episode's start again from this envelope in its scene (default: the file's own)."""
    rt_priority: int = 50
    """Realtime: SCHED_FIFO priority (1-99) of the controller and the simulated arm, as a controller
    on a real-time kernel runs; 0 leaves the scheduler alone. Without the permission the run goes on
    under the normal scheduler and report.json says so (`scheduling`)."""

    def run(self) -> int:
        from hotstick.core.can_frames import BusConfig
        from hotstick.deploy.onnx_policy import PolicyLoadError
        from hotstick.deploy.shipped import shipped_policy
        from hotstick.harness.faults import FaultPlanError, load_plan
        from hotstick.harness.hil import hil
        from hotstick.sim.episodes import scenario_from_arg, with_starts

        sc = scenario_from_arg(self.scenario)
        if self.start is not None:
            sc = with_starts(sc, self.start)
        episodes = list(range(len(sc.episodes))) if self.all_episodes else list(self.episodes)
        bad = [k for k in episodes if not 0 <= k < len(sc.episodes)]
        if bad:
            return _err(f"episode {bad[0]} does not exist: scenario '{sc.name}' lists {len(sc.episodes)}")

        def progress(done: int, total: int, r: dict) -> None:
            if total > 1:
                outcome = "success" if r["success"] else r["final_state"]
                print(f"  {done}/{total} episodes (episode {r['episode']}: {outcome})", file=sys.stderr, flush=True)

        try:
            policy = self.policy or shipped_policy("liveline")
            plan = load_plan(self.faults) if self.faults else None
            bus = BusConfig(self.bitrate, self.data_bitrate if self.can_fd else None)
            r = hil(
                sc,
                episodes,
                policy,
                self.out,
                self.duration_s,
                1.0 / self.cycle_hz,
                bus=bus,
                plan=plan,
                mode=self.mode,
                progress=progress,
                arm_process=(
                    self.arm_process == "on"
                    or (self.arm_process == "auto" and self.mode == "realtime" and plan is None)
                ),
                rt_priority=self.rt_priority if self.mode == "realtime" else 0,
            )
        except (PolicyLoadError, FaultPlanError, FileNotFoundError, ValueError, RuntimeError) as exc:
            return _err(str(exc))
        print((self.out / "report.md").read_text())
        return 0 if r["invariants_ok"] else 1


@dataclass
class Soak:
    """Realtime HIL over a stream of fresh liveline episodes for a stretch of wall time: the controller
    process's memory, open files and threads between episodes, deadline misses per minute, the
    invariants per episode (harness/soak.py)."""

    minutes: float = 30.0
    """Wall time to run for (the episode under way when it is up is the last)."""
    policy: Path | None = None
    """The ONNX policy (default: the shipped liveline policy)."""
    out: Path = Path("runs/soak")
    cycle_hz: float = 100.0
    seed: int = 0
    """Seed of the first scene; each next scene takes the next seed."""
    rt_priority: int = 50
    """SCHED_FIFO priority (1-99) of the controller and the arm; 0 leaves the scheduler alone."""

    def run(self) -> int:
        from hotstick.deploy.shipped import shipped_policy
        from hotstick.harness.soak import soak

        def progress(row: dict) -> None:
            print(
                f"  {row['ended_s'] / 60:5.1f} min: scene {row['scene_seed']} episode {row['episode']} "
                f"{'success' if row['success'] else 'no success'}, {row['deadline_misses']} misses of "
                f"{row['cycles']} cycles, RSS {row['rss_mib']:.0f} MiB, {row['python_objects']} objects, "
                f"{row['open_fds']} fds, "
                f"{row['threads']} threads{'' if row['invariants_ok'] else ', INVARIANT BROKEN'}",
                file=sys.stderr,
                flush=True,
            )

        policy = self.policy or shipped_policy("liveline")
        r = soak(policy, self.out, self.minutes, 1.0 / self.cycle_hz, self.seed, self.rt_priority, progress)
        g = r["growth_per_episode"]
        print(
            f"{r['episodes']} episodes, {r['control_s']:.0f} s of control in {self.minutes:g} min; "
            f"deadline misses {r['deadline_misses']} of {r['cycles']} cycles ({100 * r['deadline_miss_rate']:.2f} %); "
            f"invariants held in {r['invariants_ok_episodes']} of {r['episodes']}"
        )
        print(
            f"RSS {r['start']['rss_mib']:.0f} -> {r['end']['rss_mib']:.0f} MiB ({g['rss_mib']:+.2f} MiB an episode), "
            f"Python objects {r['start']['python_objects']} -> {r['end']['python_objects']} "
            f"({g['python_objects']:+.0f} an episode), open fds {r['start']['open_fds']} -> {r['end']['open_fds']}, "
            f"threads {r['start']['threads']} -> {r['end']['threads']}; wrote {self.out / 'soak.json'}"
        )
        return 0 if r["invariants_ok"] else 1


@dataclass
class HilFaults:
    """Every fault kind once, injected while the policy moves the arm (lockstep HIL): detection and
    reaction times, the fault catalogue of docs/hil.md."""

    policy: Path | None = None
    """The ONNX policy that drives (default: the shipped liveline policy)."""
    out: Path = Path("runs/hil/faults")
    scenario: str = "liveline"
    episode: int = 0
    cycle_hz: float = 100.0
    """Control cycle, as `hotstick hil`."""
    at_s: float = 0.3
    """When each fault is injected, seconds into the episode (the shipped policy moves fast then)."""
    duration_s: float = 3.0
    """Simulated seconds per run at most."""
    kinds: tuple[str, ...] = ()
    """Fault kinds to run (default: all of harness/faults.py's)."""

    def run(self) -> int:
        from hotstick.deploy.onnx_policy import PolicyLoadError
        from hotstick.deploy.shipped import shipped_policy
        from hotstick.harness.fault_catalogue import catalogue
        from hotstick.harness.faults import KINDS
        from hotstick.sim.episodes import scenario_from_arg

        kinds = self.kinds or KINDS
        unknown = [k for k in kinds if k not in KINDS]
        if unknown:
            return _err(f"unknown fault kind '{unknown[0]}': one of {', '.join(KINDS)}")
        sc = scenario_from_arg(self.scenario)
        if not 0 <= self.episode < len(sc.episodes):
            return _err(f"episode {self.episode} does not exist: scenario '{sc.name}' lists {len(sc.episodes)}")

        def progress(done: int, total: int, row: dict) -> None:
            ok = "handled" if row["handled"] and row["invariants_ok"] else "NOT HANDLED"
            print(f"  {done}/{total} {row['kind']}: {row['cause'] or 'no stop'} ({ok})", file=sys.stderr, flush=True)

        try:
            policy = self.policy or shipped_policy("liveline")
            r = catalogue(
                sc, self.episode, policy, self.out, self.cycle_hz, self.at_s, self.duration_s, kinds, progress
            )
        except (PolicyLoadError, FileNotFoundError, ValueError, RuntimeError) as exc:
            return _err(str(exc))
        print((self.out / "report.md").read_text())
        return 0 if r["all_handled"] else 1


@dataclass
class Train:
    """Train a policy (PER-DDPG, DDPG or DQN) on a family's task; `hotstick train --help` lists every
    option, `--config FILE` layers a config file under them, `--resume RUN` continues a run."""

    def run(self) -> int:  # `main` hands `train` to its own parser before this one sees it
        raise ValueError("hotstick train is parsed by its own handler (tools/train_cmd.py)")


@dataclass
class Demo:
    """The main job on the embedded default: the shipped liveline policy on the default scenario
    through the HIL harness (virtual CAN, six CiA 402 drives), rendered."""

    out: Path = Path("runs/demo")
    """Folder for the HIL report, its plots, the candump log, the video and the still."""
    scenario: str = "liveline"
    episodes: int = 3
    """How many of the scenario's episodes to run (the first is rendered)."""
    policy: Path | None = None
    """An ONNX policy to run instead of the shipped liveline one."""
    duration_s: float | None = None
    """Simulated seconds per episode at most (default: 10 s from the ready envelope, 30 s from any
    other start)."""
    cycle_hz: float = 100.0
    """Control cycle rate, Hz."""
    seed: int = 0
    """Seed of the rendering's task (the HIL run itself draws nothing)."""

    def run(self) -> int:
        from rich.console import Console
        from rich.table import Table

        from hotstick.deploy.shipped import shipped_policy
        from hotstick.harness.demo import run_demo
        from hotstick.sim.episodes import scenario_from_arg

        console = Console()
        scenario = scenario_from_arg(self.scenario)
        policy = self.policy or shipped_policy("liveline")
        n = min(self.episodes, len(scenario.episodes))
        console.print(
            f"[bold]hotstick demo[/bold]: scenario '{scenario.name}', {scenario.voltage_kv:g} kV, MAD "
            f"{scenario.clearance_m:.2f} m; policy {policy.name}; {n} episode(s) through the HIL harness "
            f"(6 CiA 402 drives on a virtual CAN bus, lockstep at {self.cycle_hz:g} Hz)"
        )
        with console.status("running the controller against the simulated drives ..."):
            result = run_demo(scenario, policy, self.out, n, self.duration_s, 1.0 / self.cycle_hz, self.seed)
        report = result.report
        table = Table(title=f"{scenario.name}: {policy.name} over CAN")
        for col in ("episode", "outcome", "cycles", "closest beyond MAD", "stops"):
            table.add_column(col)
        for r in report["per_episode"]:
            margin = r["min_clearance_m"]
            table.add_row(
                str(r["episode"]),
                "success" if r["success"] else r["final_state"],
                str(r["cycles"]),
                "-" if margin is None else f"{margin:+.3f} m",
                "; ".join(s["cause"] for s in r["stops"]) or "none",
            )
        console.print(table)
        cc = report["cycle_time_us"]
        console.print(
            f"success {report['success_rate']:.0%}; clearance violations {report['clearance_violations']}, "
            f"collisions {report['collisions']}, limit violations {report['limit_violations']}; "
            f"invariants {'held' if report['invariants_ok'] else '[red]BROKEN[/red]'}"
        )
        console.print(
            f"cycle compute p50 {cc['p50']:.0f} us, p99 {cc['p99']:.0f} us; bus load {100 * report['bus_load']:.1f} %"
        )
        console.print(f"wrote {self.out / 'report.md'}, {result.video} and the plots beside them")
        return 0 if report["invariants_ok"] else 1


class _BenchScript:
    """A bench subcommand that runs `tools/<script>.py`'s `main`, its fields passed as the script's
    own options (`--name value`, a true bool as `--name`, None left out)."""

    script: ClassVar[str]

    def run(self) -> int:
        import importlib

        argv: list[str] = []
        for f in dataclasses.fields(self):
            value, flag = getattr(self, f.name), "--" + f.name.replace("_", "-")
            if value is None:
                continue
            argv += ([flag] if value else []) if isinstance(value, bool) else [flag, str(value)]
        return importlib.import_module(f"hotstick.tools.{self.script}").main(argv)


@dataclass
class BenchEnv(_BenchScript):
    """Control steps per second of the task against a bare dm_control Environment (tools/bench_env.py)."""

    script: ClassVar[str] = "bench_env"
    steps: int = 2000
    """Control steps per measured block."""
    repeats: int = 5
    """Blocks per variant, interleaved."""
    scenario: str = "liveline"
    json: Path | None = None
    """Also write the figures (task_us_median, bare_us_median, ...) to this JSON file."""


@dataclass
class BenchReplay(_BenchScript):
    """Prioritized replay sample + priority update against cpprb's, same data (tools/bench_replay.py)."""

    script: ClassVar[str] = "bench_replay"
    quick: bool = False
    """Fewer steps (a smoke run)."""
    json: Path | None = None
    """Also write the figures to this JSON file."""


@dataclass
class BenchPolicy(_BenchScript):
    """Single-observation policy latency: onnxruntime against PyTorch eager and numpy (tools/bench_policy.py)."""

    script: ClassVar[str] = "bench_policy"
    calls: int = 5000
    """Calls per block and variant."""
    blocks: int = 5
    """Blocks per variant, interleaved."""
    json: Path | None = None
    """Also write the figures to this JSON file."""


@dataclass
class BenchSafety(_BenchScript):
    """The safety layer's stages on recorded cycles, under the loop's scheduling (tools/bench_safety.py)."""

    script: ClassVar[str] = "bench_safety"
    episodes: int = 6
    """Liveline episodes recorded."""
    seconds: float = 2.0
    """Simulated time recorded per episode."""
    json: Path | None = None
    """Also write the figures (layer_us_p99, qp_us_p99, ...) to this JSON file."""


@dataclass
class BenchUpdate(_BenchScript):
    """One learning update against SB3's TD3 at the same sizes, and its fp32 floor (tools/bench_update.py)."""

    script: ClassVar[str] = "bench_update"
    threads: int = 1
    """Torch intra-op threads, for both."""
    updates: int = 300
    """Updates per block."""
    blocks: int = 5
    """Blocks per variant, interleaved."""
    json: Path | None = None
    """Also write the figures (ours_ms_median, sb3_td3_ms_median, ...) to this JSON file."""


@dataclass
class BenchTrain(_BenchScript):
    """Where a training step's time goes: env step, actor, replay, learning update (tools/bench_train.py)."""

    script: ClassVar[str] = "bench_train"
    family: Literal["paper", "liveline"] = "paper"
    """Family whose default config and scenes are timed."""
    steps: int = 600
    """Control steps per block (and updates_per_step times as many updates)."""
    blocks: int = 5
    """Blocks per part, interleaved."""
    fill: int = 20_000
    """Transitions in the buffer before timing."""
    json: Path | None = None
    """Also write the figures to this JSON file."""


@dataclass
class BenchAll:
    """Every bench at its defaults, one after another, each writing DIR/<bench>.json."""

    json: Path = Path("bench")
    """The folder the benches' JSON files go to."""
    quick: bool = False
    """Each bench at a few iterations (a smoke run of the suite; its figures mean little)."""

    def run(self) -> int:
        quick: dict[str, dict] = {
            "env": {"steps": 50, "repeats": 1},
            "replay": {"quick": True},
            "policy": {"calls": 50, "blocks": 1},
            "safety": {"episodes": 1, "seconds": 0.2},
            "update": {"updates": 3, "blocks": 1},
            "train": {"steps": 20, "blocks": 1, "fill": 300},
        }
        benches = {
            "env": BenchEnv,
            "replay": BenchReplay,
            "policy": BenchPolicy,
            "safety": BenchSafety,
            "update": BenchUpdate,
            "train": BenchTrain,
        }
        self.json.mkdir(parents=True, exist_ok=True)
        failed = []
        for i, (name, bench) in enumerate(benches.items(), 1):
            print(f"\n== bench {name} ({i}/{len(benches)}) ==", flush=True)
            options = quick[name] if self.quick else {}
            if bench(json=self.json / f"{name}.json", **options).run() != 0:
                failed.append(name)
        if failed:
            return _err(f"bench all: {', '.join(failed)} failed")
        print(f"\nwrote {len(benches)} JSON files to {self.json}")
        return 0


@dataclass
class Bench:
    """Benchmarks; each prints medians, p99 and ratios against a peer run in the same process."""

    cmd: (
        Annotated[BenchEnv, tyro.conf.subcommand("env")]
        | Annotated[BenchReplay, tyro.conf.subcommand("replay")]
        | Annotated[BenchPolicy, tyro.conf.subcommand("policy")]
        | Annotated[BenchSafety, tyro.conf.subcommand("safety")]
        | Annotated[BenchUpdate, tyro.conf.subcommand("update")]
        | Annotated[BenchTrain, tyro.conf.subcommand("train")]
        | Annotated[BenchAll, tyro.conf.subcommand("all")]
    )

    def run(self) -> int:
        return self.cmd.run()


Command = (
    Annotated[Train, tyro.conf.subcommand("train")]
    | Annotated[Demo, tyro.conf.subcommand("demo")]
    | Annotated[Eval, tyro.conf.subcommand("eval")]
    | Annotated[Sweep, tyro.conf.subcommand("sweep")]
    | Annotated[Export, tyro.conf.subcommand("export")]
    | Annotated[VerifySafety, tyro.conf.subcommand("verify-safety")]
    | Annotated[Hil, tyro.conf.subcommand("hil")]
    | Annotated[HilFaults, tyro.conf.subcommand("hil-faults")]
    | Annotated[Soak, tyro.conf.subcommand("soak")]
    | Annotated[Render, tyro.conf.subcommand("render")]
    | Annotated[Scenarios, tyro.conf.subcommand("scenarios")]
    | Annotated[Bench, tyro.conf.subcommand("bench")]
)


def main(argv: list[str] | None = None) -> int:
    args = sys.argv[1:] if argv is None else list(argv)
    if args and args[0] == "train":
        # train layers a config file under the command line: parsed by its own handler.
        from hotstick.tools.train_cmd import train_main

        return train_main(args[1:])
    cmd = tyro.cli(
        Command,
        args=args,
        prog="hotstick",
        description="hotstick: a learned live-line UR10 controller from MuJoCo to CANopen, safely.",
        config=(tyro.conf.OmitSubcommandPrefixes,),
    )
    from hotstick.harness.backend import BackendError, PiecesFailed

    try:
        return int(cmd.run() or 0)
    except PiecesFailed as exc:  # what finished is kept: the same command again runs only the rest
        print(f"hotstick: {exc}", file=sys.stderr)
        return 1
    except BackendError as exc:
        return _err(str(exc))
    except ScenarioError as exc:
        return _err(str(exc))
    except (ValueError, FileNotFoundError) as exc:
        return _err(str(exc))
    except KeyboardInterrupt:
        return _err("interrupted")


if __name__ == "__main__":
    sys.exit(main())
