"""Compile CasADi functions to C with the system compiler, cached on disk by a structural key.

A controller describes what it needs by a *key* (a hash of everything the generated code depends
on: robot model, camera frame, number of points, horizon, options, the source of the modules that
build the expressions, the CasADi version) and a *builder* that makes the :class:`casadi.Function`.
On a cache hit the shared library is loaded and the builder is not even called, so a second run
(or a second process) compiles nothing. Without a C compiler, or when compilation fails, the
interpreted function is used instead (same results, slower).

The cache lives in ``$VSERVO_CACHE_DIR`` or, by default, ``~/.cache/vservo``. Libraries are written
under a temporary name and renamed into place, so concurrent processes compiling the same key
never load a half-written file.
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import subprocess
import tempfile
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import casadi as cs
import numpy as np

__all__ = ["BufferedCall", "CompiledFunction", "cache_dir", "clear_memory_cache", "find_compiler", "load_or_compile",
           "structure_key"]

# Flags of the generated code: -O1 compiles several times faster than -O2/-O3 on large expression
# graphs for nearly the same speed (the code is straight-line arithmetic).
DEFAULT_CFLAGS: tuple[str, ...] = ("-O1", "-fPIC", "-shared", "-fno-math-errno")

_memory: dict[str, cs.Function] = {}
_lock = threading.Lock()


@dataclass(frozen=True)
class CompiledFunction:
    """A function ready to call and how it was obtained.

    ``status`` is ``"compiled"`` (built now), ``"cached"`` (loaded from the disk cache), ``"memory"``
    (already loaded in this process) or ``"interpreted"`` (no compiler, or compilation failed: see
    ``message``). ``compile_time_s`` is the code generation + compiler time (0 unless compiled) and
    ``build_time_s`` the time spent building the CasADi expressions (0 on a cache hit).
    """

    function: cs.Function
    status: str
    key: str
    path: Path | None
    compile_time_s: float
    build_time_s: float
    message: str = ""


def cache_dir() -> Path:
    """The folder of compiled libraries: ``$VSERVO_CACHE_DIR`` or ``~/.cache/vservo``."""
    env = os.environ.get("VSERVO_CACHE_DIR")
    return Path(env).expanduser() if env else Path.home() / ".cache" / "vservo"


def find_compiler() -> str | None:
    """The C compiler to use: ``$CC`` if it exists, else gcc, cc or clang on the PATH; None if none."""
    candidates = [os.environ["CC"]] if os.environ.get("CC") else []
    candidates += ["gcc", "cc", "clang"]
    for c in candidates:
        path = shutil.which(c)
        if path:
            return path
    return None


def structure_key(parts: dict[str, Any], sources: tuple[str | Path, ...] = ()) -> str:
    """A stable hash of a JSON-able description plus the contents of the given source files.

    Hashing the sources of the modules that build the expressions invalidates the cache whenever
    that code changes, so a stale library is never loaded.
    """
    h = hashlib.sha256()
    h.update(json.dumps(parts, sort_keys=True, default=repr).encode())
    h.update(cs.CasadiMeta.version().encode())  # the same string as cs.__version__, which the stubs omit
    h.update(" ".join(DEFAULT_CFLAGS).encode())
    for src in sources:
        h.update(Path(src).read_bytes())
    return h.hexdigest()[:20]


def _compile(f: cs.Function, so_path: Path, compiler: str, cflags: tuple[str, ...]) -> None:
    so_path.parent.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory(prefix="vservo-cg-") as tmp:
        c_file = Path(tmp) / f"{f.name()}.c"
        cg = cs.CodeGenerator(c_file.name, {"with_header": False})
        cg.add(f)
        cg.generate(tmp + os.sep)  # the prefix is the output folder
        tmp_so = so_path.with_name(f".{so_path.name}.{os.getpid()}.{threading.get_ident()}.tmp")
        cmd = [compiler, *cflags, str(c_file), "-o", str(tmp_so), "-lm"]
        proc = subprocess.run(cmd, capture_output=True, text=True, check=False)
        if proc.returncode != 0:
            tmp_so.unlink(missing_ok=True)
            raise RuntimeError(f"{Path(compiler).name} failed ({proc.returncode}): {proc.stderr.strip()[:400]}")
        os.replace(tmp_so, so_path)  # atomic: other processes see the whole library or none


def load_or_compile(name: str, key: str, builder: Callable[[], cs.Function], *, compile: bool = True,
                    compiler: str | None = None, cflags: tuple[str, ...] = DEFAULT_CFLAGS) -> CompiledFunction:
    """The function ``name`` for ``key``: from memory, the disk cache, a fresh compile, or interpreted.

    ``builder`` must return a :class:`casadi.Function` named ``name`` (it is called only when the
    library is not cached, or for the interpreted fallback). ``compile=False`` skips the compiler.
    """
    full = f"{name}_{key}"
    with _lock:
        if full in _memory:
            return CompiledFunction(_memory[full], "memory", key, None, 0.0, 0.0)
    so_path = cache_dir() / f"{full}.so"
    if compile and so_path.exists():
        try:
            f = cs.external(name, str(so_path))
            with _lock:
                _memory[full] = f
            return CompiledFunction(f, "cached", key, so_path, 0.0, 0.0)
        except RuntimeError:
            so_path.unlink(missing_ok=True)  # a corrupt or incompatible library: rebuild it
    t0 = time.perf_counter()
    f = builder()
    build_time = time.perf_counter() - t0
    if f.name() != name:
        raise ValueError(f"builder returned a function named {f.name()!r}, expected {name!r}")
    if not compile:
        return CompiledFunction(f, "interpreted", key, None, 0.0, build_time, "compilation disabled")
    cc = compiler or find_compiler()
    if cc is None:
        return CompiledFunction(f, "interpreted", key, None, 0.0, build_time, "no C compiler found (gcc, cc, clang)")
    t1 = time.perf_counter()
    try:
        _compile(f, so_path, cc, cflags)
        fc = cs.external(name, str(so_path))
    except (OSError, RuntimeError) as exc:
        return CompiledFunction(f, "interpreted", key, None, 0.0, build_time, f"compilation failed: {exc}")
    compile_time = time.perf_counter() - t1
    with _lock:
        _memory[full] = fc
    return CompiledFunction(fc, "compiled", key, so_path, compile_time, build_time)


def clear_memory_cache() -> None:
    """Forget the libraries loaded in this process (the disk cache is kept); for tests."""
    with _lock:
        _memory.clear()


class BufferedCall:
    """Call a CasADi function on numpy arrays through its buffer API: no DM conversions either way.

    ``call(*args)`` takes each input as the transpose of its CasADi shape (a (rows, cols) input as a
    C-ordered (cols, rows) array: the same memory as CasADi's column-major layout) and returns each
    output the same way, as (cols, rows) arrays (fresh copies). Functions with a sparse input or
    output are called the ordinary way (``Function.call`` then ``full``), with the same result.
    """

    def __init__(self, f: cs.Function) -> None:
        self.f = f
        dense = all(f.sparsity_in(i).is_dense() for i in range(f.n_in())) and all(
            f.sparsity_out(i).is_dense() for i in range(f.n_out()))
        self._buffered = dense
        if dense:
            self._buf, self._eval = f.buffer()
            self._ins = [np.zeros(f.size_in(i)[::-1]) for i in range(f.n_in())]
            self._outs = [np.zeros(f.size_out(i)[::-1]) for i in range(f.n_out())]
            # The SWIG wrapper takes the buffer's size from the memoryview; the stubs give the C++ signature
            # (pointer, size) and numpy's buffer protocol is not a typing Buffer in them.
            for i, a in enumerate(self._ins):
                self._buf.set_arg(i, memoryview(a))  # type: ignore[call-arg, arg-type]
            for i, o in enumerate(self._outs):
                self._buf.set_res(i, memoryview(o))  # type: ignore[call-arg, arg-type]

    def __call__(self, *args: np.ndarray) -> list[np.ndarray]:
        if not self._buffered:
            res = self.f.call([cs.DM(np.asarray(a, dtype=float).T) for a in args])
            return [r.full().T for r in res]
        for dst, a in zip(self._ins, args, strict=True):
            np.copyto(dst, np.reshape(a, dst.shape))
        self._eval()
        return [o.copy() for o in self._outs]
