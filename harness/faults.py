"""Fault plans for `hotstick hil --faults plan.yaml`: what to inject, when, and what must follow.

    faults:
      - {kind: corrupt_feedback, cycle: 100, node: 2}   # a feedback frame with a flipped bit on the bus
      - {kind: feedback_jump, cycle: 150, node: 3, rad: 0.5}
      - {kind: nan_policy, cycle: 200}                  # the policy's output replaced by NaN
      - {kind: wild_policy, cycle: 200}                 # ... by 1e3 rad/s
      - {kind: drive_fault, cycle: 120, node: 4}        # the drive faults (EMCY following error)
      - {kind: stall, cycle: 80, seconds: 0.4}          # the controller sends nothing, not even heartbeats
      - {kind: drop_feedback, cycle: 60, node: 5}       # a position frame lost on the bus
      - {kind: delay_feedback, cycle: 60, node: 5}      # ... sent one cycle late (after a newer one)
      - {kind: replay_feedback, cycle: 60, node: 5}     # ... sent twice
      - {kind: counter_jump, cycle: 60, node: 5}        # the alive counter skips ahead by 5
      - {kind: nan_feedback, cycle: 60, node: 2}        # a position read as NaN
      - {kind: overrun, cycle: 60, cycles: 15}          # the loop's work takes two periods, 15 times
      - {kind: bus_off, cycle: 60}                      # the controller's CAN interface goes bus-off
      - {kind: target_in_clearance, cycle: 10}          # the target moved onto a conductor it must not near

Every kind must end in a controlled stop with the invariants held; `check` says whether it did.
"""

from __future__ import annotations

import dataclasses
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from hotstick.core.can_frames import FEEDBACK_BASE, pack_feedback, pack_feedback_fd, protect
from hotstick.core.robot import N_JOINTS
from hotstick.deploy.onnx_policy import PolicyResult, PolicyStatus
from hotstick.sim.can_arm import REST_RAD_S

KINDS = (
    "corrupt_feedback",
    "feedback_jump",
    "nan_policy",
    "wild_policy",
    "drive_fault",
    "stall",
    "drop_feedback",
    "delay_feedback",
    "replay_feedback",
    "counter_jump",
    "nan_feedback",
    "overrun",
    "bus_off",
    "target_in_clearance",
)
# Where a kind needs a parameter, the one the tests and `hotstick hil-faults` use (a node mid-arm, ...).
PARAMS: dict[str, dict] = {
    "corrupt_feedback": {"node": 2},
    "feedback_jump": {"node": 3, "rad": 0.5},
    "drive_fault": {"node": 4},
    "stall": {"seconds": 0.3},
    "drop_feedback": {"node": 5},
    "delay_feedback": {"node": 5},
    "replay_feedback": {"node": 5},
    "counter_jump": {"node": 5},
    "nan_feedback": {"node": 2},
    "overrun": {"cycles": 15},
}
TAMPER = {
    "drop_feedback": "drop",
    "delay_feedback": "delay",
    "replay_feedback": "replay",
    "counter_jump": "counter_jump",
}


@dataclass(frozen=True)
class Fault:
    kind: str
    cycle: int
    node: int = 1
    rad: float = 0.5
    seconds: float = 0.4
    cycles: int = 15
    """overrun: for how many consecutive cycles."""


class FaultPlanError(ValueError):
    pass


def load_plan(path: Path) -> list[Fault]:
    import yaml

    try:
        raw = yaml.safe_load(Path(path).read_text())
    except (OSError, yaml.YAMLError) as exc:
        raise FaultPlanError(f"{path}: cannot read the fault plan ({exc})") from None
    items = raw.get("faults") if isinstance(raw, dict) else None
    if not isinstance(items, list):
        raise FaultPlanError(f"{path}: a fault plan is a mapping with a list under 'faults'")
    out = []
    for i, f in enumerate(items):
        if not isinstance(f, dict) or f.get("kind") not in KINDS:
            raise FaultPlanError(
                f"{path}: faults[{i}].kind = {f.get('kind') if isinstance(f, dict) else f!r}: "
                f"must be one of {', '.join(KINDS)}"
            )
        try:
            out.append(Fault(**f))
        except TypeError as exc:
            raise FaultPlanError(f"{path}: faults[{i}]: {exc}") from None
    return out


class Injector:
    """The hook the controller calls each cycle; it injects the plan's faults at their cycles."""

    def __init__(self, plan: list[Fault], arm) -> None:
        self.plan, self.arm = plan, arm
        self.injected: list[tuple[Fault, int]] = []
        self.injected_at_s: list[float] = []
        """The arm's physics time at each injection."""
        self._pending: PolicyResult | None = None

    def __call__(self, ctl, fb):
        # A replaced policy output stays pending until the controller's next policy tick takes it.
        override = self._pending
        for f in self.plan:
            if f.kind == "overrun" and f.cycle <= ctl.cycle < f.cycle + f.cycles:
                if ctl.cycle == f.cycle:
                    self._record(f, ctl.cycle)
                time.sleep(2 * ctl.cycle_s)  # this cycle's work takes two periods
                continue
            if ctl.cycle != f.cycle:
                continue
            self._record(f, ctl.cycle)
            if f.kind == "corrupt_feedback":
                cob = FEEDBACK_BASE + f.node
                fd = ctl.master.bus.fd
                payload = pack_feedback_fd(0x0637, 0, 0, 0) if fd else pack_feedback(0x0637, 0)
                frame = bytearray(protect(payload, 3, cob))
                frame[2] ^= 0x04  # one bit flipped on the wire
                ctl.master.send_raw(cob, bytes(frame), fd)
                time.sleep(0.005)
                fb = ctl.master.snapshot()
            elif f.kind == "feedback_jump":
                fb.q_rad = fb.q_rad.copy()
                fb.q_rad[f.node - 1] += f.rad
            elif f.kind == "nan_policy":
                override = self._pending = PolicyResult(PolicyStatus.NONFINITE_OUTPUT, np.zeros(N_JOINTS, np.float32))
            elif f.kind == "wild_policy":
                # Observations far outside training: the artifact clips them, so force the output wild.
                wild = np.full(N_JOINTS, 1e3, np.float32)
                ok = np.all(np.abs(wild) <= ctl.policy.action_limit_rad_s)
                override = self._pending = PolicyResult(
                    PolicyStatus.OK if ok else PolicyStatus.NONFINITE_OUTPUT, np.zeros(N_JOINTS, np.float32)
                )
            elif f.kind == "drive_fault":
                self.arm.drives[f.node - 1].fault(0x8611)
            elif f.kind == "stall":
                ctl.master.pause_heartbeat()  # nothing on the bus from the controller
                if ctl.mode == "lockstep":
                    self.arm.advance(f.seconds)  # no SYNC: the drives' own clock runs meanwhile
                else:
                    time.sleep(f.seconds)
                ctl.master.resume_heartbeat()
            elif f.kind in TAMPER:
                self.arm.tamper_feedback(f.node, TAMPER[f.kind])
            elif f.kind == "nan_feedback":
                fb.q_rad = fb.q_rad.copy()
                fb.q_rad[f.node - 1] = np.nan
            elif f.kind == "bus_off":
                ctl.master.network.bus.shutdown()  # the interface refuses every frame from now on
            elif f.kind == "target_in_clearance":
                ctl.episode = dataclasses.replace(ctl.episode, target_xyz=_inside_clearance(ctl))
        return fb, override

    def _record(self, f: Fault, cycle: int) -> None:
        self.injected.append((f, cycle))
        self.injected_at_s.append(float(self.arm.physics.data.time))

    def outcomes(self, rest_rad_s: float = REST_RAD_S) -> list[dict]:
        """Per injected fault: when (cycle, physics time), how fast the arm was moving then, and how
        long until it came to rest and stayed there (None: not at rest by the end of the run)."""
        trace = np.array(self.arm.speed_trace) if self.arm.speed_trace else np.zeros((0, 2))
        out = []
        for (f, cycle), t in zip(self.injected, self.injected_at_s, strict=True):
            before = trace[trace[:, 0] <= t + 1e-9]
            rest_s = None
            if len(trace) and trace[-1, 1] < rest_rad_s:
                moving = trace[(trace[:, 0] > t + 1e-9) & (trace[:, 1] >= rest_rad_s)]
                # At rest from the first cycle after the last one that still moved.
                rest_s = float(trace[trace[:, 0] > moving[-1, 0]][0, 0] - t) if len(moving) else 0.0
            out.append(
                {
                    "kind": f.kind,
                    "cycle": cycle,
                    "t_s": t,
                    "speed_at_fault_rad_s": float(before[-1, 1]) if len(before) else 0.0,
                    "rest_after_s": rest_s,
                }
            )
        return out


def _inside_clearance(ctl) -> np.ndarray:
    """The middle of the energized conductor nearest the tool that is not its target: a target no
    conductive part may approach within the MAD (the tool would have to bring the wrist inside it)."""
    scene = ctl.scene
    if scene.n_conductors == 0:
        raise FaultPlanError("target_in_clearance needs a scenario with conductors")
    tip = ctl.kin.tip(ctl.layer.smoother.state.q_rad)
    best, point = np.inf, None
    for c in range(scene.n_conductors):
        if c == ctl.tc and scene.n_conductors > 1:
            continue
        a, b = scene.hazard_segments_m[c]
        mid = (np.asarray(a) + np.asarray(b)) / 2
        if np.linalg.norm(mid - tip) < best:
            best, point = float(np.linalg.norm(mid - tip)), mid
    return np.asarray(point, float)
