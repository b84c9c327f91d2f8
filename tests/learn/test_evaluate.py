import numpy as np

from learn.evaluate import markdown_table, run_episodes, summarize
from sim.episodes import FixedEpisode, default_scenario
from sim.task import NO_RANDOMIZATION, TaskConfig


def test_collisions_are_reported_by_contact_and_by_step():
    source = FixedEpisode(default_scenario("paper"), 0)
    config = TaskConfig(sim2real=NO_RANDOMIZATION)
    down = np.array([0.0, 1.0, 0.0, 0.0, 0.0, 0.0])  # the arm falls forward onto a post
    falls = run_episodes(lambda obs: down, source, 2, config, seed=0)
    still = run_episodes(lambda obs: np.zeros(6), source, 1, config, seed=0)
    s = summarize(falls + still)
    assert s["collision_rate"] == 2 / 3 and s["incomplete_rate"] == 1 / 3
    (pair, n), *_ = s["collisions"]["by_contact"].items()
    assert pair.startswith("upper_arm / obstacle/") and n == 2  # both falls the same: no randomization
    assert sum(s["collisions"]["by_step"].values()) == 2  # the incomplete episode is not counted
    assert s["collisions"]["by_step"]["1-10"] + s["collisions"]["by_step"]["11-30"] == 2  # a fall is quick
    assert f"collisions by contact: {pair} 2" in markdown_table(s)
    assert summarize(still)["collisions"] == {"by_contact": {}, "by_step": {"1-10": 0, "11-30": 0, "31+": 0}}
