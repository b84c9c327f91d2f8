import json


def test_bench_update_times_ours_against_sb3_td3_and_writes_the_json(capsys, tmp_path):
    # A tiny run: the figures are not asserted against each other (shared machines are noisy), only
    # that both updates are timed for real, the floor is counted and the JSON carries the named keys.
    from hotstick.tools.bench_update import main

    out_json = tmp_path / "update.json"
    assert main(["--updates", "3", "--blocks", "1", "--json", str(out_json)]) == 0
    out = capsys.readouterr().out
    assert "ours / SB3 (median):" in out and "floor:" in out
    doc = json.loads(out_json.read_text())
    assert doc["bench"] == "update"
    for key in ("ours_ms_median", "ours_ms_p99", "sb3_td3_ms_median", "sb3_td3_ms_p99", "floor_ms"):
        assert doc[key] > 0, key
    assert doc["ours_ms_median"] <= doc["ours_ms_p99"]
    # An update of twin 256 x 256 critics and an actor at batch 128 is a few hundred MFLOP.
    assert 100 < doc["update_mflop"] < 1000
    machine = doc["machine"]
    assert isinstance(machine["idle"], bool) and len(machine["load_average_start"]) == 3
