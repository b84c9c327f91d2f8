import json

from hotstick.tools.cli import main


def test_adversarial_episodes_through_the_layer_break_nothing(tmp_path, capsys):
    # The CI-sized run: 200 adversarial episodes of 0.3 s across both families, in two worker processes.
    out = tmp_path / "report.json"
    args = ["verify-safety", "--episodes", "200", "--duration-s", "0.3", "--seed", "3", "--json", str(out)]
    assert main([*args, "--workers", "2"]) == 0
    r = json.loads(out.read_text())
    for key in (
        "episodes",
        "clearance_violations",
        "collisions",
        "limit_violations",
        "min_clearance_m",
        "intervention_rate",
        "per_policy",
    ):
        assert key in r
    assert r["episodes"] == 200 and r["physics_steps"] == 200 * 150
    assert r["clearance_violations"] == r["collisions"] == r["limit_violations"] == 0
    assert set(r["per_policy"]) == {"random", "greedy", "ram", "limits", "chatter"}
    assert r["failure_rate_upper_95"] == 3 / 200
    assert all(v["episodes"] == 40 for v in r["per_policy"].values())
    assert len(list((tmp_path / "report.json.parts").glob("chunk-*.json"))) == 8
    # The figures of the run, from its chunks.
    from hotstick.tools.verify_figures import main as figures

    assert figures([str(tmp_path / "report.json.parts"), "--out", str(tmp_path / "fig")]) == 0
    for name in ("clearance", "compute"):
        assert (tmp_path / f"fig-{name}.png").stat().st_size > 5000
    assert "200 episodes in 8 chunks" in capsys.readouterr().out


def test_the_layer_keeps_its_record_from_stowed_and_arbitrary_starts_with_the_shipped_policy(tmp_path):
    # Chunks cycle through the families and, per round of them, the start kinds. Stowed starts, the
    # shipped paper policy (the stack: its transfer first) among the adversaries: nothing fails. From
    # arbitrary starts the invariants hold too; the tracking budget is counted apart there (an arm
    # braking every joint from full speed beside a joint limit can lag past it, docs/safety.md).
    from hotstick.deploy.shipped import shipped_policy
    from hotstick.harness.verify import verify

    out = tmp_path / "report.json"
    args = ["verify-safety", "--episodes", "100", "--duration-s", "1.0", "--seed", "4", "--json", str(out)]
    args += ["--starts", "stowed", "ready", "--policy", str(shipped_policy("paper")), "--workers", "2"]
    assert main(args) == 0
    r = json.loads(out.read_text())
    assert r["starts"] == ["stowed", "ready"]
    assert {k: v["episodes"] for k, v in r["per_start"].items()} == {"stowed": 50, "ready": 50}
    assert r["clearance_violations"] == r["collisions"] == r["limit_violations"] == r["tracking_exceeded"] == 0
    assert r["per_policy"]["trained"]["episodes"] > 0
    anywhere = verify(50, ("paper", "liveline"), 6, 1.0, None, starts=("any",), workers=2)
    assert anywhere["per_start"]["any"]["episodes"] == 50
    assert anywhere["clearance_violations"] == anywhere["collisions"] == anywhere["limit_violations"] == 0


def test_a_verification_on_ray_counts_exactly_what_the_local_one_counts(local_ray, tmp_path):
    from hotstick.deploy.shipped import shipped_policy
    from hotstick.harness.backend import Backend
    from hotstick.harness.verify import verify

    setup = dict(families=("paper", "liveline"), seed=8, duration_s=0.3, policy_path=shipped_policy("liveline"))
    local = verify(16, **setup, chunk_size=4, starts=("ready", "stowed"))
    on_ray = verify(16, **setup, chunk_size=4, starts=("ready", "stowed"), backend=Backend("ray"))
    for key in ("episodes", "clearance_violations", "collisions", "limit_violations", "min_clearance_m"):
        assert on_ray[key] == local[key], key
    # Everything but the cycle compute times (which are this machine's, and noisy) is the same.
    for by in ("per_policy", "per_start"):
        for k, counts in local[by].items():
            assert {**on_ray[by][k], "cycle_compute_us": None} == {**counts, "cycle_compute_us": None}, (by, k)
    assert on_ray["physics_steps"] == local["physics_steps"] > 0 and on_ray["brakes"] == local["brakes"]
