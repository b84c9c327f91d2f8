import json
import subprocess
import sys

import numpy as np
import onnx
import pytest
import torch

from hotstick.core.observation import LAYOUT, ObservationLayout
from hotstick.deploy.onnx_policy import OnnxPolicy, PolicyLoadError, PolicyStatus, file_sha256
from hotstick.learn.export import export_policy, policy_metadata
from hotstick.learn.networks import Actor


@pytest.fixture(scope="module")
def artifact(tmp_path_factory):
    torch.manual_seed(1)
    d = tmp_path_factory.mktemp("art")
    actor = Actor(LAYOUT.size, (32, 32))
    obs = np.random.default_rng(0).normal(size=(500, LAYOUT.size)).astype(np.float32)
    meta = policy_metadata({"algo": "ddpg"}, "ddpg", "paper", 0, {})
    export_policy(actor, d / "good.onnx", metadata=meta, parity_obs=obs)
    return d / "good.onnx", actor, obs


def _variant(artifact, tmp_path, edit) -> str:
    model = onnx.load(artifact[0])
    edit(model)
    path = tmp_path / "variant.onnx"
    onnx.save(model, path)
    return str(path)


OTHER_FIELDS = [["q_rad", 6], ["dq", 6], *LAYOUT.to_dict()["fields"][2:]]


def _rename_input(model, name):
    old = model.graph.input[0].name
    model.graph.input[0].name = name
    for node in model.graph.node:
        for i, x in enumerate(node.input):
            if x == old:
                node.input[i] = name


def _set_meta(key, value):
    def edit(model):
        for p in model.metadata_props:
            if p.key == key:
                p.value = value

    return edit


def test_loads_and_matches_the_actor(artifact):
    path, actor, obs = artifact
    policy = OnnxPolicy(path, policy_rate_hz=20.0)
    for row in obs[:20]:
        r = policy.infer(row)
        assert r.status == PolicyStatus.OK
        with torch.no_grad():
            np.testing.assert_allclose(r.action_rad_s, actor(torch.as_tensor(row[None]))[0].numpy(), atol=1e-5)


def test_non_finite_observation_or_output_is_never_passed_on(artifact, tmp_path):
    policy = OnnxPolicy(artifact[0])
    bad = artifact[2][0].copy()
    bad[3] = np.nan
    r = policy.infer(bad)
    assert r.status == PolicyStatus.NONFINITE_INPUT and not r.action_rad_s.any()
    assert policy.infer(np.zeros(5)).status == PolicyStatus.NONFINITE_INPUT  # wrong size: refused, no raise

    def poison(model):
        w = model.graph.initializer[-1]
        arr = onnx.numpy_helper.to_array(w).copy()
        arr[...] = np.nan
        w.CopyFrom(onnx.numpy_helper.from_array(arr, w.name))

    nan_policy = OnnxPolicy(_variant(artifact, tmp_path, poison))
    r = nan_policy.infer(artifact[2][0])
    assert r.status == PolicyStatus.NONFINITE_OUTPUT and not r.action_rad_s.any()


@pytest.mark.parametrize(
    ("edit", "message"),
    [
        (_set_meta("hotstick.schema", "hotstick.policy/2"), "schema"),
        (_set_meta("hotstick.robot_id", "ur5e"), "robot_id"),
        (
            _set_meta(
                "hotstick.observation_layout",
                json.dumps({**LAYOUT.to_dict(), "fields": [["q_rad", 6], ["dq", 6]] + LAYOUT.to_dict()["fields"][2:]}),
            ),
            "observation field 1",
        ),
        (_set_meta("hotstick.policy_rate_hz", "50"), "policy_rate_hz"),
        (_set_meta("hotstick.action", json.dumps({"units": "deg/s", "size": 6})), "action"),
        (lambda m: m.metadata_props.pop(), "metadata missing"),
        (lambda m: _rename_input(m, "x"), "inputs"),
    ],
    ids=["schema", "robot", "layout", "rate", "units", "missing", "input-name"],
)
def test_mismatches_are_refused_naming_the_field(artifact, tmp_path, edit, message):
    with pytest.raises(PolicyLoadError, match=message):
        OnnxPolicy(_variant(artifact, tmp_path, edit), policy_rate_hz=20.0)


def test_truncated_foreign_and_pinned_files(artifact, tmp_path):
    data = artifact[0].read_bytes()
    (tmp_path / "trunc.onnx").write_bytes(data[: len(data) // 2])
    with pytest.raises(PolicyLoadError, match="not a loadable ONNX"):
        OnnxPolicy(tmp_path / "trunc.onnx")
    (tmp_path / "text.onnx").write_text("hello")
    with pytest.raises(PolicyLoadError):
        OnnxPolicy(tmp_path / "text.onnx")
    with pytest.raises(PolicyLoadError, match="no such file"):
        OnnxPolicy(tmp_path / "missing.onnx")
    good = file_sha256(artifact[0])
    assert OnnxPolicy(artifact[0], pinned_sha256=good).sha256 == good
    with pytest.raises(PolicyLoadError, match="pinned"):
        OnnxPolicy(artifact[0], pinned_sha256="0" * 64)


def _bare_onnx(module: torch.nn.Module, n_in: int, path, layout: dict | None = None) -> None:
    """`module` exported as ONNX with the artifact's metadata, saying `layout` (default: this build's)."""
    torch.onnx.export(
        module,
        (torch.zeros(1, n_in),),
        path,
        input_names=["obs"],
        output_names=["action"],
        dynamic_axes={"obs": {0: "b"}},
        opset_version=17,
        dynamo=False,
    )
    model = onnx.load(path)
    meta = {**policy_metadata({}, "ddpg", "paper", 0, {}), "hotstick.weights_sha256": "0" * 64}
    if layout is not None:
        meta["hotstick.observation_layout"] = json.dumps(layout)
    for k, v in meta.items():
        model.metadata_props.add(key=k, value=v)
    onnx.save(model, path)


def test_wrong_input_shape_is_refused(tmp_path):
    class Small(torch.nn.Module):
        def forward(self, obs):
            return obs[:, :6]

    _bare_onnx(Small(), 10, tmp_path / "small.onnx")
    with pytest.raises(PolicyLoadError, match="input obs"):
        OnnxPolicy(tmp_path / "small.onnx")


def test_a_policy_trained_on_the_leading_fields_gets_those(tmp_path):
    """Layouts grow only at the end: an obs/1 artifact (no setpoint acceleration, 84 inputs) loads
    and is fed the first 84 entries of the current observation."""
    old = ObservationLayout(LAYOUT.fields[:-1], "hotstick.obs/1")
    torch.manual_seed(2)
    actor = Actor(old.size, (32, 32))
    _bare_onnx(actor, old.size, tmp_path / "old.onnx", old.to_dict())
    policy = OnnxPolicy(tmp_path / "old.onnx")
    assert policy.policy_layout == old and old.size == 84
    obs = np.random.default_rng(3).normal(size=LAYOUT.size).astype(np.float32) * 0.3
    full = policy.infer(obs)
    assert full.status == PolicyStatus.OK
    full = full.action_rad_s.copy()
    with torch.no_grad():
        np.testing.assert_allclose(full, actor(torch.as_tensor(obs[None, : old.size]))[0].numpy(), atol=1e-5)
    np.testing.assert_array_equal(policy.infer(obs[: old.size]).action_rad_s, full)  # its own size works too
    obs[old.size :] = 5.0  # the fields it was not trained on do not reach it
    np.testing.assert_array_equal(policy.infer(obs).action_rad_s, full)
    assert policy.infer(obs[: old.size - 1]).status == PolicyStatus.NONFINITE_INPUT


def test_a_policy_wanting_a_field_the_controller_does_not_build_is_refused(artifact, tmp_path):
    fields = [*LAYOUT.to_dict()["fields"], ["wind_m_s", 3]]
    edit = _set_meta("hotstick.observation_layout", json.dumps({**LAYOUT.to_dict(), "fields": fields}))
    with pytest.raises(PolicyLoadError, match="wind_m_s"):
        OnnxPolicy(_variant(artifact, tmp_path, edit))
    same_fields_other_version = _set_meta(
        "hotstick.observation_layout", json.dumps({**LAYOUT.to_dict(), "version": "x"})
    )
    with pytest.raises(PolicyLoadError, match="version"):
        OnnxPolicy(_variant(artifact, tmp_path, same_fields_other_version))


def test_the_controller_path_never_imports_torch():
    code = "import sys, deploy.onnx_policy; assert 'torch' not in sys.modules, 'torch imported'; print('ok')"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert out.returncode == 0, out.stderr
