import dataclasses

import numpy as np

from hotstick.core.observation import N_ARM
from hotstick.learn.evaluate import EpisodeRecord, markdown_table, run_episodes, summarize
from hotstick.sim.episodes import FamilyEpisodes, FixedEpisode, default_scenario
from hotstick.sim.task import NO_RANDOMIZATION, Outcome, TaskConfig, make_env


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


def test_the_tool_pressed_on_its_line_is_reported():
    import dataclasses

    from tests.sim.test_task import pressing_episode

    scenario, reach = pressing_episode()  # the tool meets its line 0.3 m short of the target
    source = FixedEpisode(scenario, 0)
    config = dataclasses.replace(TaskConfig(sim2real=NO_RANDOMIZATION), time_limit_s=3.0)
    pressed = run_episodes(reach, source, 1, config, seed=0)
    idle = run_episodes(lambda obs: np.zeros(6), source, 1, config, seed=0)
    assert pressed[0].line_contact_steps > 10 and idle[0].line_contact_steps == 0
    s = summarize(pressed + idle)
    assert s["line_contact_rate"] == 0.5
    assert "tool on its target conductor before the target in 50.0 % of episodes" in markdown_table(s)


def test_rates_are_reported_by_the_target_conductor():
    def rec(phase, outcome):
        return EpisodeRecord(outcome, 1, 0.0, 20, 0.1, 0.1, target_conductor=phase)

    recs = [
        rec("B", Outcome.COLLISION),
        rec("A", Outcome.SUCCESS),
        rec("B", Outcome.SUCCESS),
        rec("A", Outcome.SUCCESS),
    ]
    phases = summarize(recs)["by_target_conductor"]
    assert list(phases) == ["A", "B"]
    assert phases["A"]["success_rate"] == 1.0 and phases["B"]["collision_rate"] == 0.5
    assert "by target conductor: A: 2 episodes, 100.0 % success, 0.0 % collision; B: 2 episodes" in markdown_table(
        summarize(recs)
    )
    assert summarize([EpisodeRecord(Outcome.SUCCESS, 1, 0.0, 20, np.inf, 0.1)])["by_target_conductor"] == {}


def test_rates_are_reported_by_how_near_the_start_pose_is_to_a_hazard():
    def rec(start_m, outcome):
        return EpisodeRecord(outcome, 1, 0.0, 20, np.inf, 0.1, start_clearance_m=start_m)

    recs = [
        rec(0.01, Outcome.COLLISION),
        rec(0.03, Outcome.SUCCESS),
        rec(0.07, Outcome.CLEARANCE),
        rec(0.15, Outcome.INCOMPLETE),
        rec(0.5, Outcome.SUCCESS),
        rec(0.2, Outcome.SUCCESS),
    ]
    bins = summarize(recs)["by_start_clearance"]
    assert list(bins) == ["0-0.05", "0.05-0.1", "0.1-0.2", "0.2+"]
    assert [b["episodes"] for b in bins.values()] == [2, 1, 1, 2]
    assert bins["0-0.05"]["collision_rate"] == 0.5 and bins["0.05-0.1"]["collision_rate"] == 1.0
    assert bins["0.1-0.2"]["incomplete_rate"] == 1.0 and bins["0.2+"]["success_rate"] == 1.0
    assert "by start clearance: 0-0.05 m: 2 episodes, 50.0 % collision; 0.05-0.1 m: 1 episodes" in markdown_table(
        summarize(recs)
    )
    assert summarize(recs)["by_start_tool_clearance"] == {}  # no episode with a tool
    with_tool = [dataclasses.replace(r, start_tool_clearance_m=0.5 - r.start_clearance_m) for r in recs]
    tool_bins = summarize(with_tool)["by_start_tool_clearance"]
    assert [b["episodes"] for b in tool_bins.values()] == [1, 0, 0, 5]
    assert tool_bins["0-0.05"]["success_rate"] == 1.0  # 0.5 - 0.5: the last start's
    table = markdown_table(summarize(with_tool))
    assert "by the tool's start clearance: 0-0.05 m: 1 episodes, 0.0 % collision" in table


def test_the_tools_start_clearance_is_recorded_for_a_scene_with_a_tool():
    source = FixedEpisode(default_scenario("liveline"), 0)
    config = dataclasses.replace(TaskConfig(sim2real=NO_RANDOMIZATION), time_limit_s=0.2)
    env = make_env(source, config, seed=0)
    env.reset()
    expected = env.task.true_clearances(env.task.episode.q0_rad).obstacle_distance_m[N_ARM]
    rec = run_episodes(lambda obs: np.zeros(6), source, 1, config, seed=0)[0]
    assert 0.0 < rec.start_tool_clearance_m < 5.0 and rec.start_tool_clearance_m == expected
    paper = run_episodes(lambda obs: np.zeros(6), FixedEpisode(default_scenario("paper"), 0), 1, config, seed=0)[0]
    assert paper.start_tool_clearance_m == float("inf")


def test_the_report_names_the_scenes_that_hold_the_failures():
    def rec(scene, outcome):
        return EpisodeRecord(outcome, 1, 0.0, 20, np.inf, 0.1, scene=scene)

    recs = [rec(0, Outcome.SUCCESS)] * 10 + [rec(1, Outcome.COLLISION)] * 3 + [rec(1, Outcome.SUCCESS)] * 7
    recs += [rec(2, Outcome.INCOMPLETE)] * 4 + [rec(2, Outcome.SUCCESS)] * 6
    assert summarize(recs)["episode_outcomes"] == "s" * 10 + "ccc" + "s" * 7 + "iiii" + "s" * 6
    worst = summarize(recs)["worst_scenes"]
    assert worst["scenes"] == 3
    assert [w["scene"] for w in worst["worst"]] == [1, 2]  # collisions first; a clean scene is not listed
    assert worst["worst"][0]["collision_rate"] == 0.3 and worst["worst"][1]["incomplete_rate"] == 0.4
    assert "worst scenes (of 3): #1 3 collided, 0 incomplete of 10; #2 0 collided, 4 incomplete of 10" in (
        markdown_table(summarize(recs))
    )


def test_a_family_evaluation_counts_a_new_scene_every_ten_episodes():
    recs = run_episodes(lambda obs: np.zeros(6), FamilyEpisodes("paper"), 12, TaskConfig(time_limit_s=0.2), seed=0)
    assert [r.scene for r in recs] == [0] * 10 + [1] * 2


def test_what_ended_each_stopped_episode_is_reported_by_kind_and_by_episode():
    from hotstick.learn.evaluate import EpisodeRecord, stop_kind

    monitor = "monitor: clearance at the setpoint or along its stop (wrist_3 / post_0 {} mm at 0.00 s of a 0.01 s stop)"
    recs = [
        EpisodeRecord(Outcome.INCOMPLETE, 1, 0.0, 10, 0.1, 0.1, stop=monitor.format("-6")),
        EpisodeRecord(Outcome.SUCCESS, 1, 1.0, 10, 0.1, 0.1),
        EpisodeRecord(Outcome.INCOMPLETE, 2, 0.0, 10, 0.1, 0.1, stop=monitor.format("-1")),
        EpisodeRecord(Outcome.INCOMPLETE, 3, 0.0, 10, 0.1, 0.1, stop="tracking error 19 mm (budget 30 mm)"),
        EpisodeRecord(Outcome.INCOMPLETE, 3, 0.0, 10, 0.1, 0.1),  # out of time, no stop
    ]
    s = summarize(recs)
    assert s["stops"] == {
        "monitor: clearance at the setpoint or along its stop (wrist_# / post_#)": 2,
        "tracking error # mm (budget # mm)": 1,
    }
    assert s["stopped_episodes"] == {"0": recs[0].stop, "2": recs[2].stop, "3": recs[3].stop}
    assert stop_kind("filter: primal infeasible") == "filter: primal infeasible"
    assert "stopped by the safety layer: monitor: clearance" in markdown_table(s)
    assert "stops" not in summarize(recs[1:2])
