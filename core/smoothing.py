"""Jerk-limited setpoints with Ruckig: a velocity command becomes (position, velocity, acceleration)
setpoints at the cycle rate, within each joint's velocity, acceleration and jerk limits.

The safety layer smooths its filtered command with it, and the task (`sim.task`, `jerk_limited`)
passes the policy's command through the same path, so a policy trains against the motion the
controller will make of its commands. It lives in `core` because both need it.

Velocity control interface: each cycle the target velocity is the filter's command (or zero to brake)
and Ruckig gives the next state of a time-optimal jerk-limited trajectory toward it. Objects are
allocated once; `step` returns an explicit status, never raises.
"""

from __future__ import annotations

from dataclasses import dataclass
from enum import IntEnum
from itertools import chain

import numpy as np
import ruckig

from hotstick.core.robot import DDDQ_MAX_RAD_S3, DDQ_MAX_RAD_S2, DQ_MAX_RAD_S, N_JOINTS


class SmoothStatus(IntEnum):
    OK = 0
    ERROR = 1
    """Ruckig refused the input (non-finite or out of its limits): the caller must stop."""


@dataclass(frozen=True)
class Setpoint:
    q_rad: np.ndarray
    dq_rad_s: np.ndarray
    ddq_rad_s2: np.ndarray


class JerkLimitedSmoother:
    """One Ruckig instance for the six joints, stepping once per cycle."""

    def __init__(self, cycle_s: float, *, limit_scale: float = 1.0) -> None:
        self.cycle_s = cycle_s
        self._otg = ruckig.Ruckig(N_JOINTS, cycle_s)
        self._inp = ruckig.InputParameter(N_JOINTS)
        self._out = ruckig.OutputParameter(N_JOINTS)
        inp = self._inp
        inp.control_interface = ruckig.ControlInterface.Velocity
        inp.synchronization = ruckig.Synchronization.No  # each joint as fast as its own limits allow
        inp.max_velocity = list(DQ_MAX_RAD_S * limit_scale)
        inp.max_acceleration = list(DDQ_MAX_RAD_S2 * limit_scale)
        inp.max_jerk = list(DDDQ_MAX_RAD_S3 * limit_scale)
        inp.target_acceleration = [0.0] * N_JOINTS
        self._trajectory = ruckig.Trajectory(N_JOINTS)
        self.state = Setpoint(np.zeros(N_JOINTS), np.zeros(N_JOINTS), np.zeros(N_JOINTS))

    @property
    def synchronized(self) -> bool:
        """Whether the joints move in step (Ruckig's phase synchronization: along the command, a straight
        line in joint space where the state allows it, else all reaching it at once) rather than each
        as fast as its own limits allow. Off by default; the safety layer never synchronizes a brake
        or a backup, so each follows the stop the monitor checked."""
        return self._inp.synchronization == ruckig.Synchronization.Phase

    @synchronized.setter
    def synchronized(self, on: bool) -> None:
        self._inp.synchronization = ruckig.Synchronization.Phase if on else ruckig.Synchronization.No

    def reset(
        self, q_rad: np.ndarray, dq_rad_s: np.ndarray | None = None, ddq_rad_s2: np.ndarray | None = None
    ) -> None:
        """Start from a measured state (at rest unless given)."""
        z = np.zeros(N_JOINTS)
        self.state = Setpoint(
            np.array(q_rad, float),
            z.copy() if dq_rad_s is None else np.array(dq_rad_s, float),
            z.copy() if ddq_rad_s2 is None else np.array(ddq_rad_s2, float),
        )

    def _load(self, target_velocity_rad_s: np.ndarray) -> bool:
        """Put the state and the target into Ruckig's input (False: the target is not finite)."""
        s, inp = self.state, self._inp
        target = np.asarray(target_velocity_rad_s, float)
        if not np.all(np.isfinite(target)):
            return False
        inp.current_position = s.q_rad.tolist()
        inp.current_velocity = s.dq_rad_s.tolist()
        inp.current_acceleration = s.ddq_rad_s2.tolist()
        inp.target_velocity = np.clip(target, -DQ_MAX_RAD_S, DQ_MAX_RAD_S).tolist()
        return True

    def step(self, target_velocity_rad_s: np.ndarray) -> tuple[SmoothStatus, Setpoint]:
        """Advance one cycle toward the target velocity; the new setpoint becomes the state."""
        if not self._load(target_velocity_rad_s):
            return SmoothStatus.ERROR, self.state
        out = self._out
        try:
            res = self._otg.update(self._inp, out)
        except (RuntimeError, ValueError):
            return SmoothStatus.ERROR, self.state
        if res not in (ruckig.Result.Working, ruckig.Result.Finished):
            return SmoothStatus.ERROR, self.state
        self.state = Setpoint(np.array(out.new_position), np.array(out.new_velocity), np.array(out.new_acceleration))
        return SmoothStatus.OK, self.state

    def steps_toward(self, target_velocity_rad_s: np.ndarray, n: int) -> tuple[SmoothStatus, np.ndarray, np.ndarray]:
        """The next `n` setpoints toward a target held for all of them (positions and velocities, n x 6
        each), from one trajectory: what `n` calls of `step` give (a time-optimal trajectory toward a
        fixed target continues itself; tested), at a twentieth of the cost. The last becomes the state."""
        none = np.empty((0, N_JOINTS))
        if not self._load(target_velocity_rad_s):
            return SmoothStatus.ERROR, none, none
        traj = self._trajectory
        try:
            res = self._otg.calculate(self._inp, traj)
        except (RuntimeError, ValueError):
            res = None
        if res not in (ruckig.Result.Working, ruckig.Result.Finished):
            return SmoothStatus.ERROR, none, none
        at = traj.at_time
        samples = [at((k + 1) * self.cycle_s) for k in range(n)]
        # Flattened first: numpy converts one flat iterable of floats far faster than nested lists.
        q = np.fromiter(chain.from_iterable([p for p, _, _ in samples]), float, n * N_JOINTS).reshape(n, N_JOINTS)
        dq = np.fromiter(chain.from_iterable([v for _, v, _ in samples]), float, n * N_JOINTS).reshape(n, N_JOINTS)
        self.state = Setpoint(q[-1].copy(), dq[-1].copy(), np.array(samples[-1][2]))
        return SmoothStatus.OK, q, dq
