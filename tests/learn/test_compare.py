import json

import pytest

from hotstick.learn.compare import compare, mcnemar_exact_p
from hotstick.tools.compare_evals import main


def _report(outcomes: str, seed: int = 30000) -> dict:
    return {"episode_outcomes": outcomes, "seed": seed, "scenarios": "paper"}


def test_mcnemar_exact_against_hand_counts():
    assert mcnemar_exact_p(0, 0) == 1.0
    assert mcnemar_exact_p(5, 5) == 1.0
    assert mcnemar_exact_p(0, 6) == pytest.approx(2 / 64)  # both tails of Binomial(6, 1/2) at 0
    assert mcnemar_exact_p(1, 9) == pytest.approx(2 * 11 / 1024)


def test_paired_counts_of_two_reports():
    a = _report("sssccisv")
    b = _report("ssiscsss")
    c = compare(a, b)
    assert c["episodes"] == 8

    def counts(what):
        return tuple(c[what][k] for k in ("a", "b", "only_a", "only_b"))

    assert counts("success") == (4, 6, 1, 3)
    assert counts("collision") == (3, 1, 2, 0)


def test_reports_of_other_episodes_are_refused(tmp_path, capsys):
    with pytest.raises(ValueError, match="not the same episodes"):
        compare(_report("ss"), _report("ss", seed=1))
    with pytest.raises(ValueError, match="no episode_outcomes"):
        compare({"seed": 1}, _report("s"))
    pa, pb = tmp_path / "a.json", tmp_path / "b.json"
    pa.write_text(json.dumps(_report("sc")))
    pb.write_text(json.dumps(_report("ssi")))
    assert main([str(pa), str(pb)]) == 2
    assert "not the same episodes" in capsys.readouterr().err
    pb.write_text(json.dumps(_report("cs")))
    assert main([str(pa), str(pb)]) == 0
    assert "| success | 1 | 1 | 1 | 1 | 1 |" in capsys.readouterr().out
