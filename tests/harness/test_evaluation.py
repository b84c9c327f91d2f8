import json

import pytest

from hotstick.deploy.shipped import shipped_policy
from hotstick.harness.evaluation import evaluate_policy, policy_under_test
from hotstick.learn.checkpoint import CheckpointError

LEADING_EPISODES = 40
"""How many of a shipped evaluation's 1,000 episodes the test replays: each episode has random streams
of its own, so the first N of a 1,000-episode run are the episodes of an N-episode run."""


@pytest.mark.parametrize("family", ["paper", "liveline"])
def test_each_shipped_policy_reproduces_its_committed_evaluation_episode_by_episode(family):
    committed = json.loads(shipped_policy(family, ".eval.json").read_text())
    r = evaluate_policy(shipped_policy(family), committed["scenarios"], LEADING_EPISODES, committed["seed"])
    assert r["episode_outcomes"] == committed["episode_outcomes"][:LEADING_EPISODES]
    assert r["algo"] == committed["algo"] and r["actor"] == committed["actor"]
    # Each episode counted under the phase it aimed at (paper scenes have no conductors).
    phases = r["by_target_conductor"]
    assert sum(p["episodes"] for p in phases.values()) == (LEADING_EPISODES if family == "liveline" else 0)


def test_an_artifact_takes_no_actor_and_a_broken_one_is_refused_by_name(tmp_path):
    with pytest.raises(CheckpointError, match="holds one actor"):
        policy_under_test(shipped_policy("paper"), actor="online")
    broken = tmp_path / "broken.onnx"
    broken.write_bytes(shipped_policy("paper").read_bytes()[:1000])
    with pytest.raises(CheckpointError, match=r"broken\.onnx"):
        policy_under_test(broken)
