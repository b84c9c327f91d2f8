"""`hotstick export`: a checkpoint's policy as one ONNX file that carries everything a controller needs.

Input `obs` float32 [batch, n], output `action` float32 [batch, 6] in rad/s: the observation
normalization, action scaling and clipping are inside the graph (they are buffers of the actor
module). Metadata (`metadata_props`, keys `hotstick.*`) record the schema version, observation layout,
action units and limits, policy rate, robot description, training config, seed, code version and a
hash of the weights. Parity is proven before anything is written: onnxruntime against the PyTorch
module on >= 10,000 observations recorded from the task plus edge cases; above 1e-4 rad/s the export
is refused. The file is written atomically, so a refused or failed export leaves no file.
"""

from __future__ import annotations

import hashlib
import io
import json
import warnings
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import onnx
import torch

from hotstick.core.io import atomic_write_bytes
from hotstick.core.observation import LAYOUT, SLICES
from hotstick.core.robot import DQ_MAX_RAD_S, N_JOINTS, Q_MAX_RAD, Q_MIN_RAD, ROBOT_ID

POLICY_SCHEMA = "hotstick.policy/1"
OPSET = 17
PARITY_TOL_RAD_S = 1e-4
"""Largest |onnx - torch| allowed. Both are float32 and sum in different orders: a liveline actor of
two layers of 256 differs by up to about 1e-5 rad/s on its recorded observations. 1e-4 rad/s moves a
joint 1 urad in a 10 ms cycle; a graph that lost its normalization or clipping is off by far more."""


class ExportError(RuntimeError):
    """The export was refused (parity, checker) or failed; no file was written."""


@dataclass(frozen=True)
class ExportReport:
    path: Path
    n_parity: int
    max_abs_diff_rad_s: float
    weights_sha256: str
    size_bytes: int


def weights_sha256(model: onnx.ModelProto) -> str:
    """SHA-256 over the initializers (name and raw bytes, in name order): changes iff a weight does."""
    h = hashlib.sha256()
    for init in sorted(model.graph.initializer, key=lambda t: t.name):
        h.update(init.name.encode())
        h.update(onnx.numpy_helper.to_array(init).tobytes())
    return h.hexdigest()


def record_observations(family: str, mode: str, n: int, seed: int, policy=None) -> np.ndarray:
    """Observations from the task (a random policy, or `policy`, driving), (n, obs_size) float32."""
    from hotstick.learn.config import TrainConfig
    from hotstick.learn.tasks import episode_source_for
    from hotstick.sim.task import make_env

    env = make_env(episode_source_for(TrainConfig(family=family, mode=mode)), seed=seed)
    rng = np.random.default_rng(seed)
    out = np.empty((n, LAYOUT.size), np.float32)
    ts = env.reset()
    for i in range(n):
        out[i] = ts.observation["observation"]
        a = rng.uniform(-1, 1, N_JOINTS) if policy is None or rng.random() < 0.3 else policy(out[i])
        ts = env.step(a)
        if ts.last():
            ts = env.reset()
    return out


def edge_cases(recorded: np.ndarray) -> np.ndarray:
    """Zeros, the recorded extremes, and values far outside them (the graph must clip, not explode)."""
    lo, hi = recorded.min(0), recorded.max(0)
    big = np.where(np.abs(hi) > 0, hi * 100, 100.0)
    rows = [np.zeros_like(lo), lo, hi, -big, big, (lo + hi) / 2]
    q = np.zeros(LAYOUT.size, np.float32)
    q[SLICES["q_rad"]] = Q_MAX_RAD
    rows.append(q)
    q = q.copy()
    q[SLICES["q_rad"]] = Q_MIN_RAD
    rows.append(q)
    return np.stack(rows).astype(np.float32)


def export_policy(
    module: torch.nn.Module,
    out: Path,
    *,
    metadata: dict[str, str],
    parity_obs: np.ndarray,
    tol_rad_s: float = PARITY_TOL_RAD_S,
) -> ExportReport:
    """Export `module` (raw obs -> rad/s) and prove it; raises ExportError and writes nothing on failure."""
    import onnxruntime as ort

    module = module.eval()
    buf = io.BytesIO()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # the TorchScript exporter warns it is the legacy path
        torch.onnx.export(
            module,
            (torch.zeros(1, LAYOUT.size),),
            buf,
            input_names=["obs"],
            output_names=["action"],
            dynamic_axes={"obs": {0: "batch"}, "action": {0: "batch"}},
            opset_version=OPSET,
            dynamo=False,
        )
    model = onnx.load_from_string(buf.getvalue())
    digest = weights_sha256(model)
    meta = {**metadata, "hotstick.weights_sha256": digest}
    del model.metadata_props[:]
    for k, v in sorted(meta.items()):
        model.metadata_props.add(key=k, value=v)
    model.producer_name = "hotstick"
    try:
        onnx.checker.check_model(model, full_check=True)
    except onnx.checker.ValidationError as exc:
        raise ExportError(f"onnx.checker refused the graph: {exc}") from None
    data = model.SerializeToString()

    opts = ort.SessionOptions()
    opts.intra_op_num_threads = 1
    sess = ort.InferenceSession(data, opts, providers=["CPUExecutionProvider"])
    obs = np.concatenate([parity_obs.astype(np.float32), edge_cases(parity_obs)])
    got = np.concatenate([sess.run(["action"], {"obs": chunk})[0] for chunk in np.array_split(obs, 20)])
    with torch.no_grad():
        ref = module(torch.as_tensor(obs)).numpy()
    diff = float(np.max(np.abs(got - ref)))
    if not np.all(np.isfinite(got)) or diff > tol_rad_s:
        raise ExportError(
            f"parity failed: max |onnx - torch| = {diff:.3g} rad/s over {len(obs)} observations "
            f"(tolerance {tol_rad_s:g}); nothing written"
        )
    if np.any(np.abs(got) > DQ_MAX_RAD_S + 1e-6):
        raise ExportError("the exported graph gives speeds above the joint limits; nothing written")
    atomic_write_bytes(Path(out), data)
    return ExportReport(Path(out), len(obs), diff, digest, len(data))


def policy_metadata(config: dict, algo: str, family: str, seed: int, counters: dict) -> dict[str, str]:
    """The `hotstick.*` metadata of a policy artifact (DESIGN.md's list)."""
    from hotstick.learn.run_files import code_version
    from hotstick.sim.task import TaskConfig

    def floats(a) -> list[float]:
        return [float(x) for x in a]

    return {
        "hotstick.schema": POLICY_SCHEMA,
        "hotstick.observation_layout": json.dumps(LAYOUT.to_dict()),
        "hotstick.action": json.dumps({"units": "rad/s", "size": N_JOINTS, "clipped_to_rad_s": floats(DQ_MAX_RAD_S)}),
        "hotstick.policy_rate_hz": f"{1.0 / TaskConfig().control_timestep_s:g}",
        "hotstick.robot_id": ROBOT_ID,
        "hotstick.joint_limits": json.dumps(
            {"q_min_rad": floats(Q_MIN_RAD), "q_max_rad": floats(Q_MAX_RAD), "dq_max_rad_s": floats(DQ_MAX_RAD_S)}
        ),
        "hotstick.training_config": json.dumps(config),
        "hotstick.algo": algo,
        "hotstick.family": family,
        "hotstick.seed": str(seed),
        "hotstick.code_version": code_version(),
        "hotstick.counters": json.dumps(counters),
        # The starts the policy was trained from: a controller hands over to it inside that envelope.
        "hotstick.trained_from": json.dumps(trained_from(config)),
    }


def trained_from(config: dict) -> dict:
    """The start envelope of a training config (`ready` for one recorded before the option), with
    the ready envelope's centre and spread."""
    from hotstick.sim.families import STARTS

    return {
        "start": config.get("start", "ready"),
        "ready_centre_rad": list(STARTS.ready_centre_rad),
        "ready_spread_rad": list(STARTS.ready_spread_rad),
    }


def export_checkpoint(
    checkpoint: Path, out: Path, n_parity: int = 10_000, seed: int = 123, actor: str | None = None
) -> ExportReport:
    """Load a training checkpoint, record parity observations from its family, export. `actor`
    ("online" or "target") overrides the run's recorded deployed actor; the metadata says which."""
    from hotstick.learn.agents import load_agent

    agent, cfg, ck = load_agent(checkpoint, actor=actor)
    policy = agent.policy.eval()
    rng = np.random.default_rng(seed)
    act = lambda o: agent.act(o, rng, explore=False)  # noqa: E731  (the trained policy drives part of it)
    parity = record_observations(cfg.family, cfg.mode, n_parity, seed, act)
    metadata = policy_metadata(ck["config"], cfg.algo, cfg.family, cfg.seed, ck["counters"])
    return export_policy(policy, out, metadata=metadata, parity_obs=parity)
