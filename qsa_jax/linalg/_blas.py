"""Scoped single-threaded OpenBLAS for the host back ends' iterative work.

While a host callback of :mod:`qsa_jax.linalg` iterates, every OpenBLAS loaded in the process
(numpy's and cvxopt's) is limited to :func:`set_blas_threads` threads (default 1) and restored
afterwards; numeric factorisations (BLAS-3) run with the process's own setting
(:func:`released`). The libraries are found through ``/proc/self/maps`` (Linux); elsewhere, or
for other BLAS libraries, nothing is changed. Why: ``docs/numerics.md`` ("BLAS threads").
"""
from __future__ import annotations

import contextlib
import ctypes
import os
import sys
import threading

_SYMBOLS = [
    ("openblas_set_num_threads", "openblas_get_num_threads"),
    ("scipy_openblas_set_num_threads64_", "scipy_openblas_get_num_threads64_"),
    ("scipy_openblas_set_num_threads", "scipy_openblas_get_num_threads"),
    ("openblas_set_num_threads64_", "openblas_get_num_threads64_"),
]

_LOCK = threading.RLock()
_LIBS: dict[str, tuple] = {}  # path -> (set, get), or () when the library has no such entry point
_STATE = {"threads": 1, "depth": 0, "saved": {}}


def set_blas_threads(n: int | None) -> None:
    """Threads of OpenBLAS inside the host back ends' iterative work.

    Parameters
    ----------
    n : int or None
        Default 1 (see :mod:`qsa_jax.linalg._blas` for why).  ``None`` leaves the
        process's OpenBLAS settings alone.

    Examples
    --------
    >>> set_blas_threads(None); set_blas_threads(1)
    """
    if n is not None and int(n) < 1:
        raise ValueError(f"the number of BLAS threads must be at least 1 (or None), got {n}")
    with _LOCK:
        _STATE["threads"] = None if n is None else int(n)


def _scan() -> None:
    # a new OpenBLAS arrives only with a new extension module: rescan only then (reading
    # /proc/self/maps costs milliseconds, and this runs on every host callback)
    modules = len(sys.modules)
    if modules == _STATE.get("modules"):
        return
    _STATE["modules"] = modules
    try:
        with open("/proc/self/maps") as f:
            paths = {line.split(None, 5)[-1].strip() for line in f if "openblas" in line.lower()}
    except OSError:
        return
    for path in paths:
        if path in _LIBS or not os.path.isfile(path):
            continue
        entry = ()
        try:
            lib = ctypes.CDLL(path)
            for set_name, get_name in _SYMBOLS:
                if hasattr(lib, set_name) and hasattr(lib, get_name):
                    setter, getter = getattr(lib, set_name), getattr(lib, get_name)
                    setter.argtypes, setter.restype, getter.restype = [ctypes.c_int], None, ctypes.c_int
                    entry = (setter, getter)
                    break
        except OSError:
            pass
        _LIBS[path] = entry


def _limit_new() -> None:
    """Limit every OpenBLAS not limited yet (found by a new scan: cvxopt loads its own lazily)."""
    n = _STATE["threads"]
    if n is None:
        return
    _scan()
    saved = _STATE["saved"]
    for path, entry in _LIBS.items():
        if entry and path not in saved:
            saved[path] = entry[1]()
            entry[0](n)


@contextlib.contextmanager
def limited():
    """Run the block with OpenBLAS limited to ``set_blas_threads`` threads (reentrant)."""
    with _LOCK:
        if _STATE["depth"] == 0:
            _STATE["saved"] = {}
            _limit_new()
        _STATE["depth"] += 1
    try:
        yield
    finally:
        with _LOCK:
            _STATE["depth"] -= 1
            if _STATE["depth"] == 0:
                for path, old in _STATE["saved"].items():
                    _LIBS[path][0](old)
                _STATE["saved"] = {}


@contextlib.contextmanager
def released():
    """Inside :func:`limited`: the process's own OpenBLAS threads for the block (factorizations)."""
    with _LOCK:
        active = _STATE["depth"] > 0
        for path, old in _STATE["saved"].items():
            _LIBS[path][0](old)
    try:
        yield
    finally:
        with _LOCK:
            if active and _STATE["depth"] > 0:
                n = _STATE["threads"]
                for path in _STATE["saved"]:
                    if n is not None:
                        _LIBS[path][0](n)
                _limit_new()
