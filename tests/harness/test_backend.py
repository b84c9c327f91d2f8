import re
import socket

import pytest

from hotstick.harness.backend import Backend, BackendError, PiecesFailed, Runner
from hotstick.tools.cli import main


def square_or_fail(x: int) -> int:
    if x == 3:
        raise ValueError("three is refused")
    return x * x


def _closed_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.mark.parametrize("backend", [Backend(), Backend(workers=2), Backend("ray")], ids=["here", "pool", "ray"])
def test_every_backend_gives_each_piece_its_result_and_names_the_failed_one(backend, request):
    if backend.kind == "ray":
        request.getfixturevalue("local_ray")
    got, failures = {}, []
    with Runner(backend) as runner:
        for i, r in runner.map_unordered(square_or_fail, ((x,) for x in range(6)), failures=failures):
            got[i] = r
    assert got == {0: 0, 1: 1, 2: 4, 4: 16, 5: 25}  # the others finish despite piece 3
    assert [(i, why) for i, why in failures] == [(3, "ValueError: three is refused")]
    failed_one = re.escape("1 piece failed (piece 0: ValueError: three is refused)")
    with Runner(backend) as runner, pytest.raises(PiecesFailed, match=failed_one):
        list(runner.map_unordered(square_or_fail, [(3,), (4,)]))


def test_an_unreachable_cluster_is_one_line_naming_its_address(capsys):
    address = f"127.0.0.1:{_closed_port()}"
    with pytest.raises(BackendError, match=f"cannot reach a Ray cluster at {address}"):
        Runner(Backend("ray", address=address)).__enter__()
    assert main(["verify-safety", "--episodes", "2", "--backend", "ray", "--address", address]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and address in err and "Traceback" not in err
    with pytest.raises(BackendError, match="HOST:PORT"):
        Runner(Backend("ray", address="no-port-here")).__enter__()
    with pytest.raises(BackendError, match="is for --backend ray"):
        Backend("local", address=address)
