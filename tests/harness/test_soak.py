import json

import numpy as np

from hotstick.harness.soak import growth, process_resources, summarize


def test_growth_is_the_slope_after_the_warm_up():
    assert abs(growth([100, 150, 160, 200, 200, 200, 200])) < 1e-9  # flat after the first three
    assert abs(growth([1, 1, 1, 10, 12, 14, 16]) - 2.0) < 1e-9
    assert growth([5, 6]) == 0.0  # too few points to say


def test_summary_bins_misses_by_minute_and_checks_every_episode():
    start = {"rss_mib": 300.0, "python_objects": 10**6, "open_fds": 40, "threads": 9}
    rows = [
        {"ended_s": 30.0, "cycles": 1000, "deadline_misses": 2, "success": True, "invariants_ok": True, **start},
        {"ended_s": 70.0, "cycles": 1000, "deadline_misses": 0, "success": False, "invariants_ok": True, **start},
        {"ended_s": 130.0, "cycles": 500, "deadline_misses": 5, "success": True, "invariants_ok": False, **start},
    ]
    r = summarize(rows, start, 2.0, 0.01, "p.onnx")
    assert r["deadline_misses_per_minute"] == [2, 0, 5] and r["cycles_per_minute"] == [1000, 1000, 500]
    assert r["deadline_misses"] == 7 and abs(r["deadline_miss_rate"] - 7 / 2500) < 1e-12
    assert r["invariants_ok_episodes"] == 2 and not r["invariants_ok"]
    assert r["control_s"] == 25.0 and abs(r["success_rate"] - 2 / 3) < 1e-12


def test_process_resources_are_this_process():
    r = process_resources()
    assert r["rss_mib"] > 10 and r["open_fds"] >= 3 and r["threads"] >= 1 and r["python_objects"] > 1000


def test_a_short_soak_runs_realtime_episodes_and_writes_its_report(tmp_path, capsys):
    from hotstick.tools.cli import main

    out = tmp_path / "soak"
    assert main(["soak", "--minutes", "0.05", "--out", str(out)]) == 0
    r = json.loads((out / "soak.json").read_text())
    assert r["episodes"] >= 1 and r["cycles"] > 0 and r["invariants_ok"]
    assert set(r["start"]) == set(r["end"]) == {"rss_mib", "python_objects", "open_fds", "threads"}
    assert len(r["deadline_misses_per_minute"]) >= 1 and sum(r["deadline_misses_per_minute"]) == r["deadline_misses"]
    assert (out / "soak.png").stat().st_size > 2000
    assert not [p for p in out.iterdir() if p.name.startswith("soak-")]  # the episodes' scratch is gone
    assert "episodes," in capsys.readouterr().out
    assert np.isfinite(r["growth_per_episode"]["rss_mib"])
