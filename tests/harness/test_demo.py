"""What `make demo` shows a new user: the shipped liveline policy on the default scenario, through the
whole harness (ONNX policy, safety layer, Ruckig, CANopen over python-can's virtual bus, MuJoCo)."""

from hotstick.deploy.shipped import shipped_policy
from hotstick.harness.hil import hil
from hotstick.learn.run_files import code_version
from hotstick.sim.episodes import default_scenario
from hotstick.tools.cli import Demo


def test_every_episode_of_the_demo_reaches_the_target_without_a_stop(tmp_path):
    sc = default_scenario("liveline")
    episodes = list(range(Demo.episodes))
    r = hil(sc, episodes, shipped_policy("liveline"), tmp_path, None, 0.01)
    assert r["starts"].get("ok") == 1  # one start away from the work, reached by a planned transfer
    assert r["invariants_ok"]
    assert r["clearance_violations"] == r["collisions"] == r["limit_violations"] == 0
    # Episode 0 swings the tool at its own line: each cycle's stop ended beyond the line but passed
    # through it on the way, the line held the tool, and the tracking error braked the arm at cycle 45.
    assert r["stops"] == []
    assert [e["success"] for e in r["per_episode"]] == [True] * len(episodes)
    assert r["code_version"] == code_version()  # a report names the commit it ran
