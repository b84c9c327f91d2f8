import json

from hotstick.deploy.shipped import shipped_policy
from hotstick.harness.backend import Backend
from hotstick.harness.evaluation import evaluate_policy
from hotstick.tools.cli import main


def test_an_evaluation_in_chunks_on_ray_is_the_committed_one_episode_by_episode(local_ray):
    # Chunks start mid-scene (scenes change every ten episodes, chunks every seven): each chunk is
    # handed its position in the seed's episode stream and meets exactly the one-stream episodes.
    committed = json.loads(shipped_policy("liveline", ".eval.json").read_text())
    r = evaluate_policy(
        shipped_policy("liveline"), "liveline", 30, committed["seed"], backend=Backend("ray"), chunk_episodes=7
    )
    assert r["episode_outcomes"] == committed["episode_outcomes"][:30]
    one_stream = evaluate_policy(shipped_policy("liveline"), "liveline", 30, committed["seed"])
    assert r == one_stream  # every figure of the report, scenes and time to target included


def test_through_the_layer_from_stowed_starts_chunks_give_the_one_stream_report_and_resume(local_ray, tmp_path):
    args = ["eval", "--policy", str(shipped_policy("paper")), "--scenarios", "paper", "--episodes", "5"]
    args += ["--seed", "11", "--safety", "on", "--start", "stowed", "--quiet"]
    assert main([*args, "--json", str(tmp_path / "one.json")]) == 0
    chunked = [*args, "--json", str(tmp_path / "ray.json"), "--backend", "ray"]
    assert main(chunked) == 0
    one, ray_report = (json.loads((tmp_path / f"{n}.json").read_text()) for n in ("one", "ray"))
    assert ray_report == one
    parts = tmp_path / "ray.json.parts"
    assert len(list(parts.glob("chunk-*.json"))) == 1  # 50 episodes a chunk
    # A killed run resumes from its parts: a chunk present is not run again (its file is untouched).
    kept = (parts / "chunk-00000.json").stat().st_mtime_ns
    assert main(chunked) == 0
    assert (parts / "chunk-00000.json").stat().st_mtime_ns == kept
    assert json.loads((tmp_path / "ray.json").read_text()) == one


def test_parts_of_another_evaluation_are_refused_rather_than_mixed_in(local_ray, tmp_path, capsys):
    args = ["eval", "--policy", str(shipped_policy("paper")), "--scenarios", "paper", "--episodes", "3", "--quiet"]
    args += ["--json", str(tmp_path / "r.json"), "--backend", "ray"]
    assert main([*args, "--seed", "1"]) == 0
    assert main([*args, "--seed", "2"]) == 2
    assert "holds chunks of a different evaluation (seed 1 -> 2)" in capsys.readouterr().err
