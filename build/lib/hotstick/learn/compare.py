"""Two evaluation reports of the same episodes, compared episode by episode.

`hotstick eval --seed S` gives two policies the same episodes, scenes and per-episode draws, and its
JSON keeps each episode's outcome (`episode_outcomes`). So two reports pair up: the episodes where
only one policy succeeded (or collided) say more than the two rates, and McNemar's exact test on
them says how often a difference that large comes from policies that are really alike.
"""

from __future__ import annotations

from scipy.stats import binomtest


def mcnemar_exact_p(only_a: int, only_b: int) -> float:
    """Two-sided exact McNemar p-value: the discordant pairs under Binomial(n, 1/2)."""
    n = only_a + only_b
    return 1.0 if n == 0 else float(binomtest(only_a, n, 0.5).pvalue)


def compare(a: dict, b: dict) -> dict:
    """Paired counts for success and for collision (clearance included), and their p-values."""
    for name, r in (("A", a), ("B", b)):
        if "episode_outcomes" not in r:
            raise ValueError(f"report {name} has no episode_outcomes (written before they were recorded)")
    oa, ob = a["episode_outcomes"], b["episode_outcomes"]
    if (a.get("seed"), a.get("scenarios"), len(oa)) != (b.get("seed"), b.get("scenarios"), len(ob)):
        raise ValueError(
            f"not the same episodes: A is {len(oa)} of {a.get('scenarios')!r} seed {a.get('seed')}, "
            f"B {len(ob)} of {b.get('scenarios')!r} seed {b.get('seed')}"
        )
    out: dict = {"episodes": len(oa)}
    for what, letters in (("success", "s"), ("collision", "cv")):
        only_a = sum(x in letters and y not in letters for x, y in zip(oa, ob))
        only_b = sum(y in letters and x not in letters for x, y in zip(oa, ob))
        out[what] = {
            "a": sum(x in letters for x in oa),
            "b": sum(y in letters for y in ob),
            "only_a": only_a,
            "only_b": only_b,
            "p": mcnemar_exact_p(only_a, only_b),
        }
    return out
