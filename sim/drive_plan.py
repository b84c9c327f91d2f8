"""A control step's jerk-limited setpoints, followed by the drives' position loop at every physics step.

The task's jerk-limited command path (`TaskConfig.jerk_limited`) gives each control step a plan of
setpoints, one per physics step. Before each physics step the drives' position loop turns the next
setpoint and the measured position into the velocity input, and the task notes whether the tool tip
is within the success tolerance (it may pass through it between two control steps).

Done in Python that is a call per physics step: 25 a control step, about a third of the task's step.
`drive_plan_kernel.c` does the same arithmetic and MuJoCo's step for the whole control step in one
call, compiled once per machine through `core.compiled`. The Python hook stays as the reference the
tests hold the kernel to, and as the path without a C compiler (HOTSTICK_JIT=0 forces it) or with a
physics stepped some other way (RK4, dm_control's non-legacy step).
"""

from __future__ import annotations

import ctypes
import os
from functools import lru_cache
from pathlib import Path

import mujoco as raw_mujoco
import numpy as np

from hotstick.core.robot import DQ_MAX_RAD_S, DRIVE_POSITION_GAIN_PER_S, N_JOINTS

_KERNEL_SOURCE = Path(__file__).with_name("drive_plan_kernel.c")
_KERNEL_FLAGS = ("-ffp-contract=off",)  # no fused multiply-adds: the same bits as numpy's arithmetic
_NEG_DQ_MAX_RAD_S = -DQ_MAX_RAD_S


@lru_cache(maxsize=1)
def _kernel() -> tuple[ctypes.CDLL, int, int] | None:
    """The compiled kernel and the addresses of mj_step1 and mj_step2, or None."""
    from hotstick.core.compiled import c_library

    lib = c_library(_KERNEL_SOURCE, _KERNEL_FLAGS)
    if lib is None:
        return None
    try:  # the library the mujoco package has loaded already (dlopen gives the same one back)
        libmujoco = ctypes.CDLL(_libmujoco_path(), mode=os.RTLD_NOLOAD | os.RTLD_GLOBAL)
    except OSError:
        return None
    p, i64, f64 = ctypes.c_void_p, ctypes.c_long, ctypes.c_double
    lib.hs_follow_plan.argtypes = [p, p, p, p, i64, i64, i64, i64, p, f64, p, p, p, p, p, f64]
    lib.hs_follow_plan.restype = ctypes.c_int
    step1 = ctypes.cast(libmujoco.mj_step1, p).value
    step2 = ctypes.cast(libmujoco.mj_step2, p).value
    return lib, step1, step2


def _libmujoco_path() -> str:
    folder = Path(raw_mujoco.__file__).parent
    names = sorted(folder.glob(f"libmujoco.so.{raw_mujoco.__version__}")) or sorted(folder.glob("libmujoco.so*"))
    if not names:
        raise OSError(f"no libmujoco.so in {folder}")
    return str(names[0])


class DrivePlan:
    """The setpoints of one control step and the tip watch, as a hook before each physics step.

    `start` loads a plan; the physics then calls the plan before each of its steps (or, through
    `follow`, runs all of them in C). `reached` says whether the tip was within the tolerance before
    any of the steps since `start`.
    """

    def __init__(self, tip_site: int, tolerance_m: float, *, use_kernel: bool = True) -> None:
        self.tip_site = int(tip_site)
        self.tolerance2 = float(tolerance_m) ** 2
        self.feed = np.zeros((1, N_JOINTS))
        """Per physics step: setpoint velocity + gain x setpoint position (the position loop's fixed part)."""
        self.next_step = 0
        self.reached = False
        self._target = np.zeros(3)
        self._kernel = _kernel() if use_kernel else None

    @property
    def uses_kernel(self) -> bool:
        """True when `follow` runs the compiled loop."""
        return self._kernel is not None

    def start(self, q_plan: np.ndarray, dq_plan: np.ndarray, target_xyz: np.ndarray) -> None:
        """A new control step's setpoints (n x 6 positions and velocities) toward the target."""
        self.feed = np.ascontiguousarray(dq_plan + DRIVE_POSITION_GAIN_PER_S * q_plan, dtype=np.float64)
        self._target = np.ascontiguousarray(target_xyz, dtype=np.float64)
        self.next_step, self.reached = 0, False

    def __call__(self, physics) -> None:
        """Before one physics step: note the tip, then the drives' velocity input from the next setpoint."""
        d = physics.data.ptr  # raw MjData and two ufuncs: dm_control's named access and np.clip cost more
        x, t = d.site_xpos[self.tip_site], self._target
        dx, dy, dz = float(x[0] - t[0]), float(x[1] - t[1]), float(x[2] - t[2])
        self.reached |= dx * dx + dy * dy + dz * dz <= self.tolerance2
        k = min(self.next_step, len(self.feed) - 1)
        self.next_step += 1
        v = self.feed[k] - DRIVE_POSITION_GAIN_PER_S * d.qpos[:N_JOINTS]
        np.minimum(np.maximum(v, _NEG_DQ_MAX_RAD_S, out=v), DQ_MAX_RAD_S, out=d.ctrl)

    def follow(self, physics, n_steps: int) -> None:
        """`n_steps` of (this hook, mj_step2, mj_step1) in C: dm_control's unrolled legacy step. The
        caller has run mj_step1 for the current state and checks the physics' warnings afterwards."""
        lib, step1, step2 = self._kernel
        model, data = physics.model.ptr, physics.data.ptr
        if data.ctrl.shape[0] != N_JOINTS or data.qpos.shape[0] < N_JOINTS:
            raise ValueError(f"the drive plan needs {N_JOINTS} actuators first, found {data.ctrl.shape[0]}")
        reached = lib.hs_follow_plan(
            model._address,  # the bindings' raw mjModel* and mjData*
            data._address,
            step1,
            step2,
            int(n_steps),
            self.next_step,
            len(self.feed),
            N_JOINTS,
            self.feed.ctypes.data,
            float(DRIVE_POSITION_GAIN_PER_S),
            DQ_MAX_RAD_S.ctypes.data,  # float64, contiguous
            data.qpos.ctypes.data,
            data.ctrl.ctypes.data,
            data.site_xpos[self.tip_site].ctypes.data,
            self._target.ctypes.data,
            self.tolerance2,
        )
        self.next_step += int(n_steps)
        self.reached |= bool(reached)
