"""OnnxPolicy: the controller's view of a policy artifact. onnxruntime only, no torch anywhere here.

Load refuses a file that does not fit, naming the field and both values: not ONNX or truncated, wrong
input/output names or shapes, missing metadata, another schema version, another robot description,
another observation layout, another policy rate, or (when the controller pins one) another SHA-256.
In the cycle nothing raises: `infer` returns a status the loop acts on, and a non-finite observation
or output is never passed on. One intra-op thread, input and output buffers allocated once.
"""

from __future__ import annotations

import hashlib
import json
from dataclasses import dataclass
from enum import IntEnum
from pathlib import Path

import numpy as np
import onnxruntime as ort

from hotstick.core.observation import LAYOUT, ObservationLayout
from hotstick.core.robot import DQ_MAX_RAD_S, N_JOINTS, ROBOT_ID

POLICY_SCHEMA = "hotstick.policy/1"
REQUIRED_KEYS = (
    "hotstick.schema",
    "hotstick.observation_layout",
    "hotstick.action",
    "hotstick.policy_rate_hz",
    "hotstick.robot_id",
    "hotstick.weights_sha256",
)


class PolicyLoadError(ValueError):
    """The artifact is refused; the message names what and why."""


class PolicyStatus(IntEnum):
    OK = 0
    NONFINITE_INPUT = 1
    NONFINITE_OUTPUT = 2
    RUNTIME_ERROR = 3


@dataclass(frozen=True)
class PolicyResult:
    status: PolicyStatus
    action_rad_s: np.ndarray
    """Joint velocities (6,); zeros unless status is OK. A view of a buffer reused every call."""


def file_sha256(path: Path) -> str:
    h = hashlib.sha256()
    with Path(path).open("rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


class OnnxPolicy:
    """A checked policy artifact, one observation per call."""

    def __init__(
        self,
        path: str | Path,
        *,
        layout: ObservationLayout = LAYOUT,
        robot_id: str = ROBOT_ID,
        policy_rate_hz: float | None = None,
        pinned_sha256: str | None = None,
    ) -> None:
        path = Path(path)
        if not path.is_file():
            raise PolicyLoadError(f"{path}: no such file")
        self.path = path
        self.sha256 = file_sha256(path)
        if pinned_sha256 is not None and self.sha256 != pinned_sha256.lower():
            raise PolicyLoadError(f"{path}: sha256 {self.sha256}, the controller is pinned to {pinned_sha256}")
        opts = ort.SessionOptions()
        opts.intra_op_num_threads = 1
        opts.inter_op_num_threads = 1
        opts.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
        try:
            self.session = ort.InferenceSession(str(path), opts, providers=["CPUExecutionProvider"])
        except Exception as exc:  # onnxruntime raises its own exception types for bad files
            raise PolicyLoadError(f"{path}: not a loadable ONNX model ({type(exc).__name__}: {exc})".strip()) from None
        self._check_io(path)
        meta = dict(self.session.get_modelmeta().custom_metadata_map)
        self.metadata = meta
        missing = [k for k in REQUIRED_KEYS if k not in meta]
        if missing:
            raise PolicyLoadError(f"{path}: metadata missing {', '.join(missing)}")
        if meta["hotstick.schema"] != POLICY_SCHEMA:
            raise PolicyLoadError(f"{path}: schema: policy {meta['hotstick.schema']!r}, controller {POLICY_SCHEMA!r}")
        if meta["hotstick.robot_id"] != robot_id:
            raise PolicyLoadError(f"{path}: robot_id: policy {meta['hotstick.robot_id']!r}, controller {robot_id!r}")
        try:
            got_layout = ObservationLayout.from_dict(json.loads(meta["hotstick.observation_layout"]))
            action = json.loads(meta["hotstick.action"])
            self.policy_rate_hz = float(meta["hotstick.policy_rate_hz"])
        except (ValueError, KeyError, TypeError) as exc:
            raise PolicyLoadError(f"{path}: metadata not readable ({exc})") from None
        why = layout.mismatch(got_layout)
        if why:
            raise PolicyLoadError(f"{path}: {why}")
        if action.get("units") != "rad/s" or action.get("size") != N_JOINTS:
            raise PolicyLoadError(f"{path}: action: policy {action}, controller wants 6 joint velocities in rad/s")
        if policy_rate_hz is not None and abs(self.policy_rate_hz - policy_rate_hz) > 1e-9:
            raise PolicyLoadError(
                f"{path}: policy_rate_hz: policy {self.policy_rate_hz:g}, controller {policy_rate_hz:g}"
            )
        ins = self.session.get_inputs()
        if len(ins[0].shape) != 2 or ins[0].shape[1] != got_layout.size or ins[0].type != "tensor(float)":
            raise PolicyLoadError(
                f"{path}: input obs: policy {ins[0].type} {ins[0].shape}, its metadata's layout "
                f"float32 [batch, {got_layout.size}]"
            )
        self.layout = layout
        self.policy_layout = got_layout
        """The layout the policy was trained on: `layout` itself or its leading fields."""
        # Allocated once, bound once: each call copies the observation in and reads the action out.
        self._obs = np.zeros((1, got_layout.size), np.float32)
        self._sizes = (layout.size, got_layout.size)
        self._act = np.zeros((1, N_JOINTS), np.float32)
        self._zero = np.zeros(N_JOINTS, np.float32)
        self._binding = self.session.io_binding()
        self._binding.bind_cpu_input("obs", self._obs)
        self._binding.bind_output("action", "cpu", 0, np.float32, self._act.shape, self._act.ctypes.data)
        self._limit = DQ_MAX_RAD_S.astype(np.float32)

    @property
    def algo(self) -> str:
        """The algorithm that trained the policy, as its metadata says ("onnx" when it does not)."""
        return self.metadata.get("hotstick.algo", "onnx")

    @property
    def training_config(self) -> dict | None:
        """The resolved training config the metadata carries, or None."""
        raw = self.metadata.get("hotstick.training_config")
        return json.loads(raw) if raw else None

    @property
    def trained_from(self) -> str:
        """The start envelope the policy was trained from (`ready` for an artifact that does not say)."""
        raw = self.metadata.get("hotstick.trained_from")
        return json.loads(raw).get("start", "ready") if raw else "ready"

    def normalized(self, obs: np.ndarray) -> np.ndarray:
        """The action as the task takes it, each joint's velocity over its speed limit; zeros (hold
        still) where `infer` refuses the observation or the output."""
        r = self.infer(np.asarray(obs, np.float32))
        return r.action_rad_s / DQ_MAX_RAD_S if r.status == PolicyStatus.OK else np.zeros(N_JOINTS)

    @property
    def action_limit_rad_s(self) -> np.ndarray:
        """Each joint's speed limit: an output beyond it is refused (`PolicyStatus.NONFINITE_OUTPUT`)."""
        return self._limit

    def _check_io(self, path: Path) -> None:
        ins, outs = self.session.get_inputs(), self.session.get_outputs()
        if [i.name for i in ins] != ["obs"]:
            raise PolicyLoadError(f"{path}: inputs: policy {[i.name for i in ins]}, controller ['obs']")
        if [o.name for o in outs] != ["action"]:
            raise PolicyLoadError(f"{path}: outputs: policy {[o.name for o in outs]}, controller ['action']")
        shape_out = outs[0].shape
        if len(shape_out) != 2 or shape_out[1] != N_JOINTS or outs[0].type != "tensor(float)":
            raise PolicyLoadError(
                f"{path}: output action: policy {outs[0].type} {shape_out}, controller float32 [batch, 6]"
            )

    def infer(self, obs: np.ndarray) -> PolicyResult:
        """One observation (`layout.size,`, or the policy's own size) -> joint velocities in rad/s, with a
        status. A policy trained on leading fields of the layout gets those. Never raises."""
        try:
            if len(obs) not in self._sizes:
                return PolicyResult(PolicyStatus.NONFINITE_INPUT, self._zero)
            self._obs[0] = obs[: self._obs.shape[1]]
        except (ValueError, TypeError):
            return PolicyResult(PolicyStatus.NONFINITE_INPUT, self._zero)
        if not np.isfinite(self._obs).all():
            return PolicyResult(PolicyStatus.NONFINITE_INPUT, self._zero)
        try:
            self.session.run_with_iobinding(self._binding)
        except Exception:
            return PolicyResult(PolicyStatus.RUNTIME_ERROR, self._zero)
        a = self._act[0]
        if not np.isfinite(a).all() or (np.abs(a) > self._limit * 1.0001).any():
            return PolicyResult(PolicyStatus.NONFINITE_OUTPUT, self._zero)
        return PolicyResult(PolicyStatus.OK, a)
