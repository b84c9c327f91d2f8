import casadi as ca
import numpy as np

from hotstick.core import compiled
from hotstick.core.compiled import CompiledFunction


def _fn(k: int) -> ca.Function:
    x = ca.SX.sym("x", 2)
    return ca.Function(f"scaled_{k}", [x], [x * float(k)])


def test_the_loaded_functions_are_bounded_and_an_evicted_one_still_works(monkeypatch):
    # A stream of new scenes asks for a new native function per set of rows: the cache keeps the most
    # recent LOADED_KEPT; one still in use keeps working, and one asked for again is loaded again.
    monkeypatch.setattr(compiled, "LOADED_KEPT", 3)
    first = CompiledFunction(_fn(1001))
    for k in range(1002, 1008):
        CompiledFunction(_fn(k))
    assert len(compiled._loaded) <= 3
    np.testing.assert_array_equal(first(np.array([1.0, 2.0]))[0], [1001.0, 2002.0])
    again = CompiledFunction(_fn(1001))
    np.testing.assert_array_equal(again(np.array([1.0, 2.0]))[0], [1001.0, 2002.0])
