"""Where independent pieces of work run: in this process, in a pool of local processes, or as Ray
tasks on a Ray instance started here or on a running cluster.

A piece is a call `fn(*args)` of a module-level function whose result depends on its arguments
alone (verification and evaluation chunks carry their seeds and stream positions), so the backend
decides where work runs, never what it gives. Results come back as they finish, each with the
index of its call. A piece that raises, or whose worker dies after Ray's retries, is reported with
its index once the others have finished: one lost piece costs only itself.

    with Runner(Backend("ray", address="10.0.0.5:6379")) as runner:
        for i, result in runner.map_unordered(run_chunk, calls):
            ...
"""

from __future__ import annotations

import os
import socket
import sys
from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass
from typing import Any

BACKENDS = ("local", "ray")
RAY_RETRIES = 2
"""Times Ray runs a piece again whose worker died (a killed process, a lost node)."""
TICK_S = 5.0
"""Seconds between progress calls while pieces run."""
CONNECT_TIMEOUT_S = 5.0
"""How long to wait for a cluster's address to answer before saying it cannot be reached."""


class BackendError(RuntimeError):
    """The backend cannot run the work: Ray missing, a cluster out of reach, a bad setting."""


class PiecesFailed(BackendError):
    """Some pieces raised or lost their workers for good; the others finished (and were kept)."""


@dataclass(frozen=True)
class Backend:
    kind: str = "local"
    """local: this machine; ray: Ray tasks, on a local Ray instance or the cluster at `address`."""
    address: str | None = None
    """A running Ray cluster's head, HOST:PORT (`ray start --head` prints it), or "auto"; None with
    kind ray starts a Ray instance in this process for the length of the command."""
    workers: int = 1
    """local: processes running pieces at once (1: in this process). ray without an address: more
    than 1 limits the Ray instance started here to that many CPUs (else it has all of them)."""
    cpus_per_piece: float = 1.0
    """The CPUs Ray reserves for each piece."""

    def __post_init__(self) -> None:
        if self.kind not in BACKENDS:
            raise BackendError(f"backend {self.kind!r}: must be one of {', '.join(BACKENDS)}")
        if self.address is not None and self.kind != "ray":
            raise BackendError(f"--address {self.address} is for --backend ray")
        if self.workers < 0:
            raise BackendError(f"workers = {self.workers}: must be 0 or more")

    @property
    def chunked(self) -> bool:
        """Whether the work is cut into pieces (one local process runs it as one stream instead)."""
        return self.kind == "ray" or self.workers > 1


def die_with_parent(parent_pid: int) -> None:
    """A pool worker (or a job's process) ends when the process that started it does: a SIGTERM or
    SIGKILL to the parent alone left them computing for nobody, on every core (PR_SET_PDEATHSIG)."""
    import ctypes
    import signal

    if sys.platform.startswith("linux"):
        ctypes.CDLL(None, use_errno=True).prctl(1, signal.SIGTERM)  # 1 = PR_SET_PDEATHSIG
    if os.getppid() != parent_pid:  # the parent died before the request above: nothing will signal
        os._exit(1)


def check_reachable(address: str, timeout_s: float = CONNECT_TIMEOUT_S) -> None:
    """BackendError naming `address` unless something answers there (ray.init itself would retry
    for minutes). "auto" and ray:// client addresses are left to Ray."""
    if address == "auto":
        return
    host_port = address.removeprefix("ray://")
    host, sep, port = host_port.rpartition(":")
    if not sep or not port.isdigit():
        raise BackendError(f"--address {address}: expected HOST:PORT, for example 10.0.0.5:6379")
    try:
        socket.create_connection((host, int(port)), timeout=timeout_s).close()
    except OSError as exc:
        raise BackendError(f"cannot reach a Ray cluster at {address}: {exc.strerror or exc}") from None


def connect_ray(backend: Backend):
    """The `ray` module, connected as `backend` says; True as second value when started here."""
    try:
        import ray
    except ImportError:
        raise BackendError("--backend ray needs Ray: pip install 'hotstick[cluster]'") from None
    if backend.address is not None:
        check_reachable(backend.address)
    if ray.is_initialized():  # already connected in this process (an application that called ray.init)
        return ray, False
    kwargs: dict[str, Any] = {"include_dashboard": False, "log_to_driver": False, "logging_level": "ERROR"}
    if backend.address is not None:
        ray.init(address=backend.address, **kwargs)
    else:
        ray.init(num_cpus=backend.workers if backend.workers > 1 else None, **kwargs)
    return ray, True


class Runner:
    """Runs pieces on a backend; a context manager that owns the pool or the Ray connection."""

    def __init__(self, backend: Backend) -> None:
        self.backend = backend
        self._pool = None
        self._ray = None
        self._started_ray = False

    def __enter__(self) -> Runner:
        if self.backend.kind == "ray":
            self._ray, self._started_ray = connect_ray(self.backend)
        elif self.backend.workers > 1:
            import concurrent.futures
            import multiprocessing

            self._pool = concurrent.futures.ProcessPoolExecutor(
                self.backend.workers,
                mp_context=multiprocessing.get_context("spawn"),  # no MuJoCo or ONNX state inherited
                initializer=die_with_parent,
                initargs=(os.getpid(),),
            )
        return self

    def __exit__(self, *exc) -> None:
        if self._pool is not None:
            self._pool.shutdown(cancel_futures=True)
            self._pool = None
        if self._started_ray:
            self._ray.shutdown()
            self._started_ray = False

    @property
    def slots(self) -> int:
        """Pieces worth keeping in flight at once."""
        if self._ray is not None:
            return max(1, int(self._ray.cluster_resources().get("CPU", 1) / self.backend.cpus_per_piece))
        return max(1, self.backend.workers)

    @property
    def ray(self):
        """The connected `ray` module (backend ray only)."""
        if self._ray is None:
            raise BackendError("not a Ray backend, or not entered")
        return self._ray

    def map_unordered(
        self,
        fn: Callable,
        calls: Iterable[tuple],
        tick: Callable[[], None] | None = None,
        failures: list[tuple[int, str]] | None = None,
    ) -> Iterator[tuple[int, Any]]:
        """(index, result) for each call of `fn` as it finishes. `calls` is read lazily, a few ahead
        of the pieces running, so it may be computed while they run. `tick()` is called every few
        seconds while pieces run (progress). The pieces that failed go into `failures` as (index,
        why) when given, else PiecesFailed names them at the end."""
        failed: list[tuple[int, str]] = [] if failures is None else failures
        if self._ray is not None:
            yield from self._map_ray(fn, calls, failed, tick)
        elif self._pool is not None:
            yield from self._map_pool(fn, calls, failed, tick)
        else:
            for i, args in enumerate(calls):
                try:
                    result = fn(*args)
                except Exception as exc:  # reported with the others' results kept
                    failed.append((i, _why(exc)))
                    continue
                yield i, result
        if failed and failures is None:
            shown = "; ".join(f"piece {i}: {why}" for i, why in failed[:5])
            raise PiecesFailed(f"{len(failed)} piece{'s' * (len(failed) > 1)} failed ({shown})")

    def _map_pool(self, fn, calls, failed, tick) -> Iterator[tuple[int, Any]]:
        import concurrent.futures

        def wait(handles: list) -> set:
            return concurrent.futures.wait(handles, TICK_S, return_when=concurrent.futures.FIRST_COMPLETED)[0]

        submit = self._pool.submit
        yield from self._pipelined(lambda args: submit(fn, *args), wait, lambda f: f.result(), calls, failed, tick)

    def _map_ray(self, fn, calls, failed, tick) -> Iterator[tuple[int, Any]]:
        ray = self._ray
        remote = ray.remote(num_cpus=self.backend.cpus_per_piece, max_retries=RAY_RETRIES)(fn)

        def wait(handles: list) -> list:
            return ray.wait(handles, num_returns=1, timeout=TICK_S)[0]

        yield from self._pipelined(lambda args: remote.remote(*args), wait, ray.get, calls, failed, tick)

    def _pipelined(self, submit, wait, fetch, calls, failed, tick) -> Iterator[tuple[int, Any]]:
        """Keep 2 * slots pieces submitted, reading `calls` only as room frees up."""
        pending: dict = {}
        todo = enumerate(calls)
        exhausted = False
        while True:
            while not exhausted and len(pending) < 2 * self.slots:
                nxt = next(todo, None)
                if nxt is None:
                    exhausted = True
                    break
                pending[submit(nxt[1])] = nxt[0]
            if not pending:
                return
            done = wait(list(pending))
            if not done and tick is not None:
                tick()
            for handle in done:
                i = pending.pop(handle)
                try:
                    yield i, fetch(handle)
                except Exception as exc:  # the piece raised, or (Ray) its worker was lost for good
                    failed.append((i, _why(exc)))


def _why(exc: BaseException) -> str:
    """One line for a failed piece: Ray wraps a piece's exception as RayTaskError(cause)."""
    cause = getattr(exc, "cause", None) or exc
    first = str(cause).strip().splitlines()
    return f"{type(cause).__name__}: {first[0] if first else ''}"
