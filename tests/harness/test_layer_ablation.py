import pytest

from hotstick.deploy.shipped import shipped_policy
from hotstick.harness.evaluation import evaluate_policy
from hotstick.harness.layer_ablation import PARTS, PartPerScene, layer_ablation, safety_config
from hotstick.safety.filter import SafetyConfig

EPISODES = 3


def test_an_unknown_part_is_refused_by_name_before_any_episode():
    with pytest.raises(ValueError, match=r"'monitor'.*smoother"):
        layer_ablation(shipped_policy("liveline"), "liveline", EPISODES, 30000, parts=("smoother", "monitor"))
    with pytest.raises(ValueError, match="unknown part"):
        PartPerScene("everything", None)


def test_alone_and_the_whole_layer_are_the_evaluations_own_episodes_and_each_part_is_paired_with_alone():
    policy = shipped_policy("liveline")
    r = layer_ablation(policy, "liveline", EPISODES, 30000)
    alone = evaluate_policy(policy, "liveline", EPISODES, 30000)
    layered = evaluate_policy(policy, "liveline", EPISODES, 30000, safety=True)
    assert r["alone"]["episode_outcomes"] == alone["episode_outcomes"]
    assert r["parts"]["layer"]["episode_outcomes"] == layered["episode_outcomes"]
    assert tuple(r["parts"]) == PARTS
    a = r["alone"]["episode_outcomes"]
    for part in PARTS:
        b = r["parts"][part]["episode_outcomes"]
        s = r["parts"][part]["against_alone"]["success"]
        assert len(b) == EPISODES
        assert (s["only_a"], s["only_b"]) == (
            sum(x == "s" and y != "s" for x, y in zip(a, b)),
            sum(y == "s" and x != "s" for x, y in zip(a, b)),
        )


def test_the_layers_configuration_is_set_field_by_field_and_a_bad_field_is_refused_by_name():
    cfg = safety_config(["barrier_rate_per_s=3", "max_rows=12"])
    assert cfg.barrier_rate_per_s == 3.0 and cfg.max_rows == 12
    assert cfg.tolerance == SafetyConfig().tolerance
    for bad, why in (
        ("gamma=3", "not FIELD=VALUE"),
        ("barrier_rate_per_s", "not FIELD=VALUE"),
        ("broad_phase=0", "not a number"),
        ("max_rows=1.5", "not an integer"),
    ):
        with pytest.raises(ValueError, match=why):
            safety_config([bad])
