import pytest

from hotstick.deploy.shipped import shipped_policy
from hotstick.harness.evaluation import evaluate_policy
from hotstick.harness.layer_ablation import PARTS, PartPerScene, layer_ablation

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
