import json

import numpy as np
import onnx
import onnxruntime as ort
import pytest
import torch

from hotstick.core.observation import LAYOUT
from hotstick.core.robot import DQ_MAX_RAD_S
from hotstick.learn.export import ExportError, export_policy, policy_metadata, record_observations, weights_sha256
from hotstick.learn.networks import Actor, QNetwork, discrete_actions


@pytest.fixture(scope="module")
def recorded():
    return record_observations("paper", "random", 2000, seed=0)


def _export(tmp_path, module=None, recorded=None, **kw):
    torch.manual_seed(0)
    module = module or Actor(LAYOUT.size, (32, 32))
    module.norm.update(torch.as_tensor(recorded))
    meta = policy_metadata({"algo": "per-ddpg"}, "per-ddpg", "paper", 0, {"global_step": 0})
    return module, export_policy(module, tmp_path / "p.onnx", metadata=meta, parity_obs=recorded, **kw)


def test_export_is_checked_carries_metadata_and_matches_torch(tmp_path, recorded):
    module, report = _export(tmp_path, recorded=recorded)
    model = onnx.load(report.path)
    onnx.checker.check_model(model, full_check=True)
    meta = {p.key: p.value for p in model.metadata_props}
    for key in (
        "hotstick.schema",
        "hotstick.observation_layout",
        "hotstick.action",
        "hotstick.policy_rate_hz",
        "hotstick.robot_id",
        "hotstick.training_config",
        "hotstick.seed",
        "hotstick.code_version",
        "hotstick.weights_sha256",
        "hotstick.joint_limits",
        "hotstick.trained_from",
    ):
        assert key in meta, key
    assert json.loads(meta["hotstick.observation_layout"]) == LAYOUT.to_dict()
    assert json.loads(meta["hotstick.trained_from"])["start"] == "ready"  # a config that does not say
    assert meta["hotstick.weights_sha256"] == weights_sha256(model) == report.weights_sha256
    assert report.max_abs_diff_rad_s <= 1e-5 and report.n_parity > len(recorded)
    # Batch dimension is dynamic; scaling and clipping are inside the graph.
    sess = ort.InferenceSession(str(report.path), providers=["CPUExecutionProvider"])
    batch = np.concatenate([recorded[:7], np.full((2, LAYOUT.size), 1e6, np.float32)])
    out = sess.run(["action"], {"obs": batch})[0]
    assert out.shape == (9, 6)
    assert np.all(np.abs(out) <= DQ_MAX_RAD_S + 1e-6)
    with torch.no_grad():
        np.testing.assert_allclose(out, module(torch.as_tensor(batch)).numpy(), atol=1e-5)


def test_dqn_exports_its_greedy_action_in_rad_s(tmp_path, recorded):
    q = QNetwork(LAYOUT.size, (32,), discrete_actions())
    _, report = _export(tmp_path, module=q, recorded=recorded)
    sess = ort.InferenceSession(str(report.path), providers=["CPUExecutionProvider"])
    out = sess.run(["action"], {"obs": recorded[:50]})[0]
    table = (discrete_actions().numpy() * DQ_MAX_RAD_S).astype(np.float32)
    assert all(np.any(np.all(np.isclose(row, table), axis=1)) for row in out)


def test_refused_export_writes_nothing(tmp_path, recorded):
    with pytest.raises(ExportError, match="parity"):
        _export(tmp_path, recorded=recorded, tol_rad_s=-1.0)
    assert not (tmp_path / "p.onnx").exists()
    assert not list(tmp_path.iterdir())


def test_cli_export_from_a_run(tmp_path):
    import dataclasses

    from hotstick.learn.config import TrainConfig
    from hotstick.learn.train import train
    from hotstick.tools.cli import main

    cfg = TrainConfig(
        family="paper",
        out=tmp_path / "run",
        total_steps=300,
        learning_starts=100,
        hidden=(32, 32),
        batch_size=32,
        buffer_size=1000,
        eval_every_episodes=10**6,
    )
    out = train(dataclasses.replace(cfg, deployed_actor="target"))
    assert (
        main(["export", "--checkpoint", str(out), "--out", str(tmp_path / "x.onnx"), "--parity-observations", "500"])
        == 0
    )
    # The artifact is the actor the run deploys: here the Polyak-averaged target, not the online actor.
    from hotstick.deploy.onnx_policy import OnnxPolicy
    from hotstick.learn.agents import load_agent

    agent, _, _ = load_agent(out / "policy.pt")
    obs = record_observations("paper", "random", 20, 0, lambda o: np.zeros(6))
    onnx = np.stack([OnnxPolicy(tmp_path / "x.onnx").infer(o).action_rad_s for o in obs])
    with torch.no_grad():
        target, online = (m(torch.as_tensor(obs)).numpy() for m in (agent.actor_target, agent.actor))
    np.testing.assert_allclose(onnx, target, atol=1e-4)
    assert np.abs(onnx - online).max() > 1e-3
    assert (tmp_path / "x.onnx").stat().st_size < 5 * 2**20

    # `--actor online` takes the other actor of the same run, and the artifact's metadata says so.
    assert main(["export", "--checkpoint", str(out), "--out", str(tmp_path / "o.onnx"), "--actor", "online"]) == 0
    other = OnnxPolicy(tmp_path / "o.onnx")
    np.testing.assert_allclose(np.stack([other.infer(o).action_rad_s.copy() for o in obs]), online, atol=1e-4)
    assert json.loads(other.metadata["hotstick.training_config"])["deployed_actor"] == "online"
    # eval chooses the same way and reports which actor ran; an artifact holds one, so it refuses the option.
    report = tmp_path / "e.json"
    online_eval = ["eval", "--policy", str(out / "policy.pt"), "--episodes", "2", "--actor", "online"]
    assert main([*online_eval, "--json", str(report)]) == 0
    assert json.loads(report.read_text())["actor"] == "online"
    assert main(["eval", "--policy", str(tmp_path / "x.onnx"), "--episodes", "2", "--json", str(report)]) == 0
    assert json.loads(report.read_text())["actor"] == "target"
    assert main(["eval", "--policy", str(tmp_path / "x.onnx"), "--episodes", "2", "--actor", "target"]) == 2
    assert main(["export", "--checkpoint", str(tmp_path / "nope.pt"), "--out", str(tmp_path / "y.onnx")]) == 2
    assert not (tmp_path / "y.onnx").exists()


def test_the_speed_caps_inside_the_actor_reach_the_onnx_graph(tmp_path):
    from hotstick.core.observation import SLICES

    torch.manual_seed(1)
    actor = Actor(LAYOUT.size, (32,), speed_fraction=0.5, approach_slowdown_m=0.2, clearance_slowdown_m=0.2)
    with torch.no_grad():
        for p in actor.parameters():
            p.mul_(50.0)  # saturated: the output is the cap
    rng = np.random.default_rng(2)
    obs = rng.normal(size=(400, LAYOUT.size)).astype(np.float32)
    obs[:, SLICES["obstacle_distance_m"]] = rng.uniform(0.0, 0.4, size=(400, 8))
    obs[:, SLICES["conductor_margin_m"]] = rng.uniform(0.0, 0.4, size=(400, 7))
    path = tmp_path / "p.onnx"
    export_policy(actor, path, metadata=policy_metadata({}, "per-ddpg", "paper", 0, {}), parity_obs=obs)
    got = ort.InferenceSession(str(path)).run(None, {"obs": obs})[0]
    with torch.no_grad():
        cap = actor.cap(torch.as_tensor(obs)).numpy()
    assert np.all(np.abs(got) <= cap * DQ_MAX_RAD_S + 1e-4)
    np.testing.assert_allclose((np.abs(got) / DQ_MAX_RAD_S).max(axis=1), cap[:, 0], rtol=1e-2)  # saturated
    assert cap.min() < 0.2 and cap.max() <= 0.5  # the ramps are exercised
