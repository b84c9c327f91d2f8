"""Fast evaluation of CasADi Functions from numpy: C code compiled once per machine, or the VM.

CasADi's virtual machine costs ~4 ns an instruction plus ~15 us of Python call overhead. Two things
remove most of that: the buffer API (inputs and outputs are preallocated numpy arrays, ~1 us a call)
and generated C compiled with the system's C compiler, cached on disk by a hash of the function, so
each function is compiled once per machine, not per process. Without a compiler, or if compiling
fails, the same Function runs in CasADi's VM: slower, identical results.

HOTSTICK_JIT=0 forces the VM; HOTSTICK_CACHE sets the cache folder (default ~/.cache/hotstick).
"""

from __future__ import annotations

import ctypes
import hashlib
import os
import shutil
import subprocess
import tempfile
import threading
import warnings
from collections import OrderedDict
from pathlib import Path

import casadi as ca
import numpy as np

LOADED_KEPT = 64
"""Native functions kept loaded for reuse, the most recently asked for. A stream of new scenes asks
for a new one per set of constrained rows; a function in use stays alive through its users."""
_loaded: OrderedDict[str, ca.Function] = OrderedDict()


def cache_dir() -> Path:
    return Path(os.environ.get("HOTSTICK_CACHE", Path.home() / ".cache" / "hotstick")) / f"casadi-{ca.__version__}"


def _compiler() -> str | None:
    if os.environ.get("HOTSTICK_JIT", "1") == "0":
        return None
    return shutil.which(os.environ.get("CC", "cc")) or shutil.which("gcc") or shutil.which("clang")


def shared_library(name: str, write_source, key: str, flags: tuple[str, ...] = ()) -> Path | None:
    """Build (once per machine) a shared library from C source; None without a working compiler.

    `write_source(folder) -> Path` writes the C file into a scratch folder; `key` identifies its
    content and `flags` (extra compiler flags) together (a hash), so a changed source builds a new
    library. The library is renamed into the cache atomically: a concurrent process sees either none
    or a complete one.
    """
    cc = _compiler()
    if cc is None:
        return None
    folder = cache_dir()
    so = folder / f"{name}_{key}.so"
    if so.exists():
        return so
    folder.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory(dir=folder) as tmp:
        src = write_source(Path(tmp))
        out = Path(tmp) / so.name
        cmd = [cc, "-O2", *flags, "-shared", "-fPIC", "-o", str(out), str(src)]
        subprocess.run(cmd, check=True, capture_output=True, timeout=300)
        os.replace(out, so)
    return so


def c_library(source: Path, flags: tuple[str, ...] = ()) -> ctypes.CDLL | None:
    """A C source file of the project compiled (once per machine, `shared_library`) and loaded; None
    without a working compiler (the caller keeps its numpy or Python path)."""
    text = source.read_text()
    key = hashlib.sha256((text + " ".join(flags)).encode()).hexdigest()[:24]

    def write(folder: Path) -> Path:
        return Path(shutil.copy(source, folder / source.name))

    try:
        so = shared_library(source.stem, write, key, flags)
    except (OSError, subprocess.SubprocessError):
        return None
    return None if so is None else ctypes.CDLL(str(so))


def native(fn: ca.Function) -> ca.Function:
    """`fn` compiled to a shared library (cached), or `fn` itself when that is not possible."""
    digest = hashlib.sha256(fn.serialize().encode()).hexdigest()[:24]
    if digest in _loaded:
        _loaded.move_to_end(digest)
        return _loaded[digest]

    def write(folder: Path) -> Path:
        gen = ca.CodeGenerator(f"{fn.name()}.c", {"with_header": False})
        gen.add(fn)
        return Path(gen.generate(str(folder) + "/"))

    try:
        so = shared_library(fn.name(), write, digest)
        ext = fn if so is None else ca.external(fn.name(), str(so))
    except (OSError, subprocess.SubprocessError, RuntimeError) as exc:
        warnings.warn(f"compiling {fn.name()} failed ({exc}); using CasADi's VM", stacklevel=2)
        ext = fn
    _loaded[digest] = ext
    while len(_loaded) > LOADED_KEPT:
        _loaded.popitem(last=False)  # loaded again from the cache on disk if asked for again
    return ext


class CompiledFunction:
    """A CasADi Function evaluated through the buffer API, natively compiled when possible.

    Inputs are copied into preallocated float64 arrays; outputs are dense, and the caller gets
    copies, so nothing returned aliases the buffers.
    """

    def __init__(self, fn: ca.Function, *, compile_native: bool = True) -> None:
        self.fn = native(fn) if compile_native else fn
        self.is_native = self.fn is not fn
        f = self.fn
        self._args = [np.zeros(f.nnz_in(i)) for i in range(f.n_in())]
        self._res = [np.zeros(f.nnz_out(i)) for i in range(f.n_out())]
        self._buf, self._eval = f.buffer()
        for i, a in enumerate(self._args):
            self._buf.set_arg(i, memoryview(a))
        for i, r in enumerate(self._res):
            self._buf.set_res(i, memoryview(r))
        self.lock = threading.Lock()
        """Held by callers that share this function across threads around `bind` and `call_free`
        (the buffers are shared: another thread's inputs could land between a copy and the call)."""

    def twin(self) -> CompiledFunction:
        """The same compiled function with buffers (and a lock) of its own: an owner binds its inputs
        once and keeps them, whoever else evaluates the function."""
        other = CompiledFunction(self.fn, compile_native=False)
        other.is_native = self.is_native
        return other

    def __call__(self, *args: np.ndarray) -> list[np.ndarray]:
        with self.lock:
            for dst, src in zip(self._args, args, strict=True):
                np.copyto(dst, np.ravel(src))
            self._eval()
            return [r.copy() for r in self._res]

    def bind(self, index: int, value: np.ndarray) -> None:
        """Set input `index` for the calls of `call_free` (inputs that change per scene, not per call)."""
        np.copyto(self._args[index], np.ravel(value))

    def call_free(self, free: tuple[int, ...], *args: np.ndarray) -> list[np.ndarray]:
        """Evaluate with inputs `free` set from `args` and every other input as last bound."""
        for i, src in zip(free, args, strict=True):
            self._args[i][:] = src
        self._eval()
        return [r.copy() for r in self._res]
