"""The controller's fixed-rate loop: CAN feedback -> observation -> OnnxPolicy -> safety layer -> CAN.

States: IDLE -> ENABLING -> RUNNING -> STOPPING -> FAULT (or DONE after reaching the target). Any
refused input (feedback missing, stale, corrupted, non-finite or jumping; a policy status other than
OK; a drive leaving operation enabled; an EMCY) and every fallback of the safety layer lead to a
controlled stop: the layer's jerk-limited brake, never the last command held. A stopped controller
moves again only after an explicit `rearm` and a new `run`, which enables the drives and restarts the
layer from the measured state. Telemetry of every cycle is kept in columns for the report.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, field
from enum import Enum

import numpy as np

from hotstick.core import cia402
from hotstick.core.kinematics import Kinematics
from hotstick.core.observation import NO_HAZARD_M, SLICES, ObservationBuilder
from hotstick.core.robot import DQ_MAX_RAD_S, N_JOINTS, RobotDescription
from hotstick.core.scenario import Episode, Scenario
from hotstick.core.scene import SceneGeometry
from hotstick.deploy.can_master import CanMaster, Feedback
from hotstick.deploy.gc_quiet import frozen_heap
from hotstick.deploy.onnx_policy import OnnxPolicy, PolicyResult, PolicyStatus
from hotstick.safety.filter import FilterStatus, SafetyConfig
from hotstick.safety.layer import CycleResult, SafetyLayer
from hotstick.safety.transfer import (
    JointSpacePlanner,
    PlanStatus,
    Transfer,
    TransferConfig,
    TransferPlan,
    policy_view,
    revolutions_from_ready,
    start_problem,
    wound_past_a_fold,
)


class ControllerState(Enum):
    IDLE = "idle"
    ENABLING = "enabling"
    RUNNING = "running"
    STOPPING = "stopping"
    FAULT = "fault"
    DONE = "done"


@dataclass
class Stop:
    cycle: int
    cause: str
    reaction_cycles: int | None = None
    """Cycles from the cause to the arm at rest (None if the run ended first)."""


@dataclass
class LoopState:
    """What a run carries from one cycle to the next."""

    fb_prev: Feedback
    """The last cycle's feedback (for the plausibility of the next)."""
    v_nom: np.ndarray
    """The policy's last command, rad/s: held between its ticks."""
    last_cmd: np.ndarray
    """The setpoint velocity sent last (the observation's `last_command_rad_s`)."""
    last_acc: np.ndarray
    """That setpoint's acceleration."""
    setpoint_q: np.ndarray
    """The position sent last (the measured state where feedback is not finite)."""
    rejected: int
    """Rejected feedback frames counted so far: one more is a stop."""
    lost: int
    """Feedback frames lost so far (alive counter gaps): one more is a stop."""


FaultHook = Callable[["Controller", Feedback], tuple[Feedback, PolicyResult | None]]
"""Called at the start of each cycle with the feedback (fault injection): the feedback to use and a
policy result to take at the next policy tick instead of the policy's, or None."""

REJECTED_FRAME = "rejected feedback frame (CRC, length, repeated or out-of-sequence counter)"


@dataclass
class Telemetry:
    t_s: list[float] = field(default_factory=list)
    wall_s: list[float] = field(default_factory=list)
    """Wall-clock start of each cycle (perf_counter), for the realtime period jitter."""
    state: list[str] = field(default_factory=list)
    q_rad: list[np.ndarray] = field(default_factory=list)
    q_cmd_rad: list[np.ndarray] = field(default_factory=list)
    dq_rad_s: list[np.ndarray] = field(default_factory=list)
    filter_status: list[int] = field(default_factory=list)
    min_margin_m: list[float] = field(default_factory=list)
    compute_us: list[float] = field(default_factory=list)
    policy_us: list[float] = field(default_factory=list)
    safety_us: list[float] = field(default_factory=list)
    policy_tick: list[bool] = field(default_factory=list)
    """The policy ran this cycle."""
    transfer: list[bool] = field(default_factory=list)
    """The planned transfer gave this cycle's nominal command."""
    v_nom_rad_s: list[np.ndarray] = field(default_factory=list)
    """The nominal command the layer was given (the policy's, held between its ticks)."""
    filter_active: list[str] = field(default_factory=list)
    """The filter's tightest row by name, or the bound that limited the command ('' without a solve)."""
    filter_change_rad_s: list[float] = field(default_factory=list)
    """|v - v_nom| of the filter's solve: how far it moved the nominal command (nan without a solve)."""

    def columns(self) -> dict[str, np.ndarray]:
        return {
            "t_s": np.array(self.t_s),
            "wall_s": np.array(self.wall_s),
            "state": np.array(self.state),
            "q_rad": np.array(self.q_rad),
            "q_cmd_rad": np.array(self.q_cmd_rad),
            "dq_rad_s": np.array(self.dq_rad_s),
            "filter_status": np.array(self.filter_status),
            "min_margin_m": np.array(self.min_margin_m),
            "compute_us": np.array(self.compute_us),
            "policy_us": np.array(self.policy_us),
            "safety_us": np.array(self.safety_us),
            "policy_tick": np.array(self.policy_tick),
            "transfer": np.array(self.transfer),
            "v_nom_rad_s": np.array(self.v_nom_rad_s),
            "filter_active": np.array(self.filter_active, dtype=str),
            "filter_change_rad_s": np.array(self.filter_change_rad_s),
        }


class Controller:
    """One episode's controller over a CanMaster, in lockstep (each cycle ends with a SYNC)."""

    def __init__(
        self,
        scenario: Scenario,
        episode: Episode,
        policy: OnnxPolicy,
        master: CanMaster,
        *,
        cycle_s: float = 0.004,
        success_tolerance_m: float = 0.05,
        feedback_timeout_s: float = 0.5,
        mode: str = "lockstep",
        tolerated_overruns: int = 10,
        stale_feedback_cycles: int = 3,
        transfer: TransferConfig | None = None,
    ) -> None:
        if mode not in ("lockstep", "realtime"):
            raise ValueError(f"mode must be 'lockstep' or 'realtime', not {mode!r}")
        self.mode = mode
        self.tolerated_overruns = tolerated_overruns
        """Consecutive overrun cycles tolerated; one more is a controlled stop (isolated overruns, a
        scheduler hiccup on a shared machine, are counted in the report but do not stop the arm)."""
        self.stale_feedback_cycles = stale_feedback_cycles
        """Realtime: feedback older than this many cycles is a controlled stop."""
        self.overruns = 0
        self._t_next = 0.0
        self._overrun_run = 0
        self._feedback_wait_s = feedback_timeout_s
        self._sync_sent_s = 0.0
        self.scenario, self.episode, self.policy, self.master = scenario, episode, policy, master
        self.cycle_s = cycle_s
        if mode == "lockstep":
            master.heartbeat_on_cycles(cycle_s)  # the drives count lockstep time in cycles too
        self.kin = Kinematics(RobotDescription(tool=scenario.tool))
        self.scene = SceneGeometry.from_scenario(scenario)
        self.tc = self.scene.conductor_index(episode.target_conductor)
        self.builder = ObservationBuilder(self.kin, self.scene)
        self.layer = SafetyLayer(
            self.kin,
            self.scene,
            position_uncertainty_m=scenario.position_uncertainty_m,
            target_conductor=self.tc,
            config=SafetyConfig(cycle_s=cycle_s),
        )
        self.policy_every = max(1, round(1.0 / (policy.policy_rate_hz * cycle_s)))
        self.planner = JointSpacePlanner(self.layer.filter.rows, transfer or TransferConfig(), self.layer.cfg)
        self.plan: TransferPlan | None = None
        """The start's plan: no transfer (already in the ready envelope), a transfer, or why not."""
        self.transfer: Transfer | None = None
        self.handoff_cycle: int | None = None
        """The cycle the policy took over from the transfer (0 without a transfer)."""
        self.revolutions_rad = np.zeros(N_JOINTS)
        """Whole revolutions taken off the joints the policy is shown (`safety.transfer.policy_view`)."""
        self._tick_phase = 0
        self.success_tolerance_m = success_tolerance_m
        self.feedback_timeout_s = feedback_timeout_s
        self.state = ControllerState.IDLE
        self.stops: list[Stop] = []
        self.telemetry = Telemetry()
        self.success = False
        self.cycle = 0

    def _cycle_io(self, q_cmd, controlword):
        self.master.send_commands(q_cmd, controlword)
        self._sync_sent_s = time.monotonic()
        self.master.sync()
        if self.mode == "realtime":
            self._wait_for_next_cycle()
            return self.master.snapshot()
        if self.master.bus_off or not self.master.wait_feedback(self._feedback_wait_s):
            return None
        return self.master.snapshot()

    def _wait_for_next_cycle(self) -> None:
        """Realtime: sleep until the next cycle's start on an absolute schedule (no drift); a cycle
        whose work ran past it is an overrun, and the schedule restarts from now."""
        self._t_next += self.cycle_s
        delay = self._t_next - time.perf_counter()
        if delay > 0:
            time.sleep(delay)
            self._overrun_run = 0
        else:
            self.overruns += 1
            self._overrun_run += 1
            self._t_next = time.perf_counter()

    def _stop(self, cause: str) -> None:
        if self.state == ControllerState.RUNNING:
            self.state = ControllerState.STOPPING
            self.stops.append(Stop(self.cycle, cause))
            self.layer.brake(cause)

    def rearm(self) -> None:
        """The explicit re-arm after a stop (DESIGN.md invariant 3): the next `run` enables the drives
        again and restarts the safety layer from the measured state."""
        if self.state in (ControllerState.FAULT, ControllerState.DONE):
            self.state = ControllerState.IDLE

    def run(self, duration_s: float, fault_hook: FaultHook | None = None) -> None:
        """Enable, then run cycles until the duration, the target, or a completed stop. A controller
        that stopped runs again only after `rearm`."""
        if self.state != ControllerState.IDLE:
            raise RuntimeError(f"controller is {self.state.value}: a stopped controller moves only after rearm()")
        # A full garbage collection of the start-up heap takes 60-160 ms (deploy/gc_quiet.py).
        with frozen_heap():
            loop = self._enable()
            if loop is None:
                return  # the start was refused: the drives were never enabled
            t_start = time.perf_counter()
            self._t_next = t_start
            self.overruns = 0
            self._overrun_run = 0
            for cycle in range(round(duration_s / self.cycle_s)):
                self.cycle = cycle
                if not self._cycle_once(loop, fault_hook):
                    break
            self.wall_s = time.perf_counter() - t_start
            # Controlled end: switch the drives off (their brakes hold the joints).
            if not self.master.bus_off:
                self._cycle_io(loop.setpoint_q, cia402.SHUTDOWN)

    # -- the phases of a run ---------------------------------------------------------------------
    def _enable(self) -> LoopState | None:
        """NMT; where the arm stands, read with the drives still disabled, checked and its transfer
        planned (None: refused, nothing enabled); then the CiA 402 enable sequence and the layer
        re-armed at the measured position, which the first command equals."""
        self.state = ControllerState.ENABLING
        self._t_next = time.perf_counter()
        self.master.start()
        q0 = self.master.enable(lambda q, cw: self._cycle_io(q, cw), admit=self._plan_start)
        if q0 is None:
            return None
        self.layer.rearm(q0)
        self.state = ControllerState.RUNNING
        fb = self.master.snapshot()
        zero = np.zeros(N_JOINTS)
        return LoopState(fb, zero, zero, zero, q0.copy(), fb.rejected, fb.lost)

    def _plan_start(self, q0: np.ndarray) -> bool:
        """Before the first motion: refuse a start outside the joint range, in contact or inside a
        clearance, and plan the transfer to the policy's start envelope (`safety.transfer`). False,
        with the arm where it stands and the controller in FAULT, when the start is refused."""
        problem = start_problem(self.layer.filter.rows, q0, self.layer.cfg)
        self.plan = self.planner.plan(q0) if problem is None else None
        if problem is None and not self.plan.ok:
            why = wound_past_a_fold(q0) or self.plan.status.value
            problem = f"no collision-free transfer to the policy's start envelope: {why}"
        if problem is not None:
            self.state = ControllerState.FAULT
            self.stops.append(Stop(0, f"start refused: {problem}", 0))
            return False
        self.transfer = Transfer(self.plan, self.planner.cfg) if self.plan.status == PlanStatus.OK else None
        self.handoff_cycle = None if self.transfer is not None else 0
        self.revolutions_rad = revolutions_from_ready(q0)
        self._tick_phase = 0
        return True

    def _cycle_once(self, loop: LoopState, fault_hook: FaultHook | None) -> bool:
        """One cycle: feedback checked, observation, policy (at its rate), safety layer, telemetry,
        then the setpoint sent with SYNC. False when the run is over."""
        t0 = time.perf_counter()
        fb = self.master.snapshot()
        v_override = None
        if fault_hook is not None:
            fb, v_override = fault_hook(self, fb)
        age = self._check_feedback(fb, loop)
        q, dq = self._measured_state(fb, loop, age)
        obs, clear = self.builder.build(q, dq, self.episode.target_xyz, self.tc, loop.last_cmd, loop.last_acc)
        policy_us = self._policy_tick(obs, q, v_override, loop)
        transferring, ticked = self.transfer is not None, self._ticked
        reached = np.linalg.norm(clear.tip_xyz_m - self.episode.target_xyz) <= self.success_tolerance_m
        if reached and self.state == ControllerState.RUNNING:
            self.success = True
            self.state = ControllerState.STOPPING
            self.layer.brake("target reached")
        v_nom = loop.v_nom if self.state == ControllerState.RUNNING else np.zeros(N_JOINTS)
        r = self.layer.step(v_nom, q, dq)
        if r.braking and self.state == ControllerState.RUNNING:
            self.state = ControllerState.STOPPING
            self.stops.append(Stop(self.cycle, r.cause))
        loop.setpoint_q = r.setpoint.q_rad
        loop.last_cmd, loop.last_acc = r.setpoint.dq_rad_s, r.setpoint.ddq_rad_s2
        compute_us = (time.perf_counter() - t0) * 1e6
        if self.mode == "lockstep":
            # Lockstep has no wall-clock deadline: the cycle's own work is measured.
            late = compute_us > self.cycle_s * 1e6
            self.overruns += late
            self._overrun_run = self._overrun_run + 1 if late else 0
        self._record(t0, q, dq, r, clear, compute_us, policy_us, loop.setpoint_q)
        self.telemetry.policy_tick.append(ticked)
        self.telemetry.transfer.append(transferring)
        self.telemetry.v_nom_rad_s.append(np.array(v_nom, float))
        loop.fb_prev = fb
        at_rest = bool(np.all(np.abs(r.setpoint.dq_rad_s) < 1e-6))
        if self.state == ControllerState.STOPPING and r.braking and at_rest:
            if self.stops and self.stops[-1].reaction_cycles is None:
                self.stops[-1].reaction_cycles = self.cycle - self.stops[-1].cycle
            self.state = ControllerState.DONE if self.success else ControllerState.FAULT
        return self._exchange(loop)

    def _check_feedback(self, fb: Feedback, loop: LoopState) -> np.ndarray | None:
        """Every refused input a controlled stop: non-finite, rejected or lost frames, an implausible
        jump, a drive out of operation enabled, an EMCY, too many overruns, stale feedback. Returns
        each drive's feedback age in realtime (None in lockstep)."""
        jump = np.abs(fb.q_rad - loop.fb_prev.q_rad)
        # A plausible jump is what full speed covers between the two samples: one cycle in lockstep;
        # in realtime the samples' own spacing, which a late cycle stretches (up to the stale-feedback
        # limit, past which the feedback is refused anyway).
        dt, age = self.cycle_s, None
        stale_s = self.stale_feedback_cycles * self.cycle_s
        if self.mode == "realtime":
            age = time.monotonic() - fb.stamp_s  # per drive, since its feedback arrived
            spacing = np.nan_to_num(fb.stamp_s - loop.fb_prev.stamp_s)
            dt = min(max(dt, float(spacing.max())), stale_s + self.cycle_s)
        if not np.all(np.isfinite(fb.q_rad)) or not np.all(np.isfinite(fb.dq_rad_s)):
            self._stop("non-finite feedback")
        elif fb.rejected > loop.rejected:
            self._stop(REJECTED_FRAME)
        elif fb.lost > loop.lost:
            self._stop(f"lost feedback frames ({fb.lost - loop.lost}, alive counter gap)")
        elif np.any(jump > 2.0 * DQ_MAX_RAD_S * dt + 1e-3):
            self._stop("implausible feedback jump")
        elif any(cia402.state_of(int(w)) != cia402.State.OPERATION_ENABLED for w in fb.statusword):
            self._stop("a drive left operation enabled")
        elif self.master.emcy:
            self._stop(f"EMCY {self.master.emcy[0][1]:#06x} from node {self.master.emcy[0][0]}")
        elif self._overrun_run > self.tolerated_overruns:
            self._stop(f"overruns: {self._overrun_run} in a row (tolerated {self.tolerated_overruns})")
        elif age is not None and np.nanmax(age) > stale_s:
            self._stop("stale feedback")
        loop.rejected, loop.lost = fb.rejected, fb.lost
        return age

    def _measured_state(self, fb: Feedback, loop: LoopState, age: np.ndarray | None) -> tuple[np.ndarray, np.ndarray]:
        """The joint state the observation and the layer see: the feedback, or the last setpoint and
        rest where it is not finite (a NaN never reaches the policy or the filter)."""
        q = fb.q_rad if np.all(np.isfinite(fb.q_rad)) else loop.setpoint_q
        dq = fb.dq_rad_s if np.all(np.isfinite(fb.dq_rad_s)) else np.zeros(N_JOINTS)
        if age is not None:
            # The drives answer each SYNC with the state at the end of the cycle it began, i.e. now.
            # A drive whose answer to the last SYNC has not arrived yet (a late cycle) is a cycle
            # behind: advanced by dq x period, or its lag reads as a tracking error.
            behind = fb.stamp_s < self._sync_sent_s
            q = q + dq * self.cycle_s * behind
        return q, dq

    def _policy_tick(self, obs: np.ndarray, q: np.ndarray, v_override: PolicyResult | None, loop: LoopState) -> float:
        """While running: the transfer's command every cycle until the handoff, then the policy at its
        rate, shown the joints as it knows them (`safety.transfer.policy_view`); a policy status other
        than OK stops the arm. Returns the microseconds it took."""
        tp = time.perf_counter()
        self._ticked = False
        if self.state == ControllerState.RUNNING and self.transfer is not None:
            v = self.transfer.command(q)
            if v is not None:
                loop.v_nom = v
                return (time.perf_counter() - tp) * 1e6
            self.transfer, self.handoff_cycle = None, self.cycle
            self._tick_phase = self.cycle % self.policy_every  # the policy's first tick is now
            self.revolutions_rad = revolutions_from_ready(q)
        if self.state == ControllerState.RUNNING and (self.cycle - self._tick_phase) % self.policy_every == 0:
            self._ticked = True
            shown = obs.astype(np.float32)
            shown[SLICES["q_rad"]] = policy_view(obs[SLICES["q_rad"]], self.revolutions_rad)
            res = self.policy.infer(shown)
            if v_override is not None:
                res = v_override
            if res.status != PolicyStatus.OK:
                self._stop(f"policy: {res.status.name.lower()}")
            else:
                loop.v_nom = np.array(res.action_rad_s, float)
        return (time.perf_counter() - tp) * 1e6

    def _record(self, t0: float, q, dq, r: CycleResult, clear, compute_us: float, policy_us: float, q_cmd) -> None:
        tel = self.telemetry
        tel.t_s.append(self.cycle * self.cycle_s)
        tel.wall_s.append(t0)
        tel.state.append(self.state.value)
        tel.q_rad.append(q.copy())
        tel.q_cmd_rad.append(q_cmd.copy())
        tel.dq_rad_s.append(dq.copy())
        tel.filter_status.append(int(r.filter.status) if r.filter is not None else int(FilterStatus.FALLBACK))
        tel.filter_active.append(r.filter.active if r.filter is not None else "")
        tel.filter_change_rad_s.append(r.filter.change_rad_s if r.filter is not None else float("nan"))
        tel.min_margin_m.append(min(clear.min_conductor_margin_m, NO_HAZARD_M))
        tel.compute_us.append(compute_us)
        tel.policy_us.append(policy_us)
        tel.safety_us.append(r.compute_s * 1e6)

    def _exchange(self, loop: LoopState) -> bool:
        """Send the setpoint and SYNC, and wait for the drives' answer. Bus-off ends the run in FAULT;
        missing feedback is a stop that goes on braking from the setpoints. False when the run is over."""
        new = self._cycle_io(loop.setpoint_q, cia402.ENABLE_OPERATION)
        if self.master.bus_off:
            # Nothing can be sent: the drives' heartbeat consumers stop the arm. Leaving this state
            # takes a re-arm and a new run, never a resume.
            self._stop(f"bus off ({self.master.bus_off})")
            self.state = ControllerState.FAULT
            return False
        if new is None:
            # Feedback missing (a dropped or delayed frame): stop, and keep commanding the brake from
            # the setpoints; later cycles wait only briefly for feedback that may not come.
            late = self.master.snapshot()
            if late.rejected > loop.rejected:
                self._stop(REJECTED_FRAME)
            self._stop("feedback timeout")
            self._feedback_wait_s = min(self._feedback_wait_s, 0.02)
        return self.state not in (ControllerState.DONE, ControllerState.FAULT)
