"""Single-observation policy latency: onnxruntime (OnnxPolicy) against PyTorch eager and numpy.

One process, the same actor (the shipped network size unless --artifact names another), the same
observations; calls interleaved in blocks so machine noise hits all three alike.

    python tools/bench_policy.py [--artifact policy.onnx] [--calls 5000]
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from hotstick.tools.bench_common import MachineWatch, write_bench_json


def _numpy_forward(actor):
    """The actor as plain numpy: normalize, clip, (Linear, ReLU)*, Linear, tanh, scale."""
    import torch

    sd = {k: v.detach().numpy().astype(np.float32) for k, v in actor.state_dict().items()}
    mean, std = sd["norm.mean"], np.sqrt(sd["norm.var"] + 1e-8)
    layers = [(sd[f"net.{i}.weight"].T.copy(), sd[f"net.{i}.bias"]) for i in range(0, 10, 2) if f"net.{i}.weight" in sd]
    scale = sd["action_scale"]
    del torch

    def f(obs: np.ndarray) -> np.ndarray:
        x = np.clip((obs - mean) / std, -5.0, 5.0)
        for w, b in layers[:-1]:
            x = np.maximum(x @ w + b, 0.0)
        w, b = layers[-1]
        return np.tanh(x @ w + b) * scale

    return f


def main(argv: list[str] | None = None) -> int:
    import torch

    from hotstick.core.observation import LAYOUT
    from hotstick.deploy.onnx_policy import OnnxPolicy
    from hotstick.learn.config import TrainConfig
    from hotstick.learn.export import export_policy, policy_metadata
    from hotstick.learn.networks import Actor

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--calls", type=int, default=5000)
    ap.add_argument("--blocks", type=int, default=5)
    ap.add_argument("--json", default=None, help="also write the figures to this JSON file")
    args = ap.parse_args(argv)
    torch.set_num_threads(1)
    torch.manual_seed(0)
    hidden = TrainConfig().hidden
    actor = Actor(LAYOUT.size, hidden).eval()
    obs = np.random.default_rng(0).normal(size=(256, LAYOUT.size)).astype(np.float32)
    actor.norm.update(torch.as_tensor(obs))
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "bench.onnx"
        export_policy(actor, path, metadata=policy_metadata({}, "per-ddpg", "paper", 0, {}), parity_obs=obs)
        onnx_policy = OnnxPolicy(path)
        np_forward = _numpy_forward(actor)

        def run_onnx(o):
            return onnx_policy.infer(o).action_rad_s

        def run_torch(o):
            with torch.inference_mode():
                return actor(torch.from_numpy(o)[None])[0]

        def run_numpy(o):
            return np_forward(o)

        variants = {"onnxruntime": run_onnx, "torch eager": run_torch, "numpy": run_numpy}
        times = {k: [] for k in variants}
        for f in variants.values():  # warm up
            for i in range(200):
                f(obs[i % 256])
        with MachineWatch() as watch:
            for _ in range(args.blocks):
                for k, f in variants.items():
                    t = np.empty(args.calls)
                    for i in range(args.calls):
                        o = obs[i % 256]
                        t0 = time.perf_counter()
                        f(o)
                        t[i] = time.perf_counter() - t0
                    times[k].append(t * 1e6)
    print(watch.line())
    print(f"actor {LAYOUT.size} -> {' -> '.join(map(str, hidden))} -> 6, one observation per call, 1 thread")
    print(f"{'variant':<13}{'median us':>10}{'p99 us':>9}{'max us':>9}")
    med, figures = {}, {}
    for k, blocks in times.items():
        t = np.concatenate(blocks)
        med[k] = np.median(t)
        key = k.replace(" eager", "").replace("onnxruntime", "onnx")
        figures |= {f"{key}_us_median": float(med[k]), f"{key}_us_p99": float(np.percentile(t, 99))}
        print(f"{k:<13}{med[k]:>10.1f}{np.percentile(t, 99):>9.1f}{t.max():>9.1f}")
    print(
        f"torch eager / onnxruntime: {med['torch eager'] / med['onnxruntime']:.2f}x; "
        f"numpy / onnxruntime: {med['numpy'] / med['onnxruntime']:.2f}x"
    )
    write_bench_json(args.json, "policy", figures, watch)
    return 0


if __name__ == "__main__":
    sys.exit(main())
