"""Counters and the LRU cache of symbolic analyses and numeric factors.

Policy
------
* Symbolic analyses are cached per ``(backend, structure)`` (at most 16) and
  reused whenever only the values change.  ``cvxopt.cholmod.numeric``
  overwrites its symbolic object, so there each cached factor owns one: a
  pattern is analysed at most once per cache slot, after which the analyses
  of evicted factors are recycled.
* Numeric factors are cached per ``(backend, structure, digest of the value
  bytes)`` in a small LRU (default 4; :func:`set_cache_size`).  A backward pass,
  or a repeated call with identical values, therefore reuses the forward
  factor.  Factors are large (tens of MB at V ~ 40k), hence the small default.
* Value digests are ``hashlib.blake2b`` of the raw input bytes, so a cache hit
  skips even the assembly of the matrix.
"""
from __future__ import annotations

import hashlib
import threading
from collections import OrderedDict
from dataclasses import asdict, dataclass

import numpy as np


@dataclass
class _Counters:
    analyses: int = 0  # symbolic analyses (orderings)
    factorizations: int = 0  # numeric factorizations
    solves: int = 0  # calls of Factor.solve
    solve_columns: int = 0  # right-hand sides solved, summed over calls
    cache_hits: int = 0
    cache_misses: int = 0
    adjoint_iterations: int = 0  # PCG iterations of eigenpair backward passes (host)


COUNTERS = _Counters()
# Held by host callbacks for their whole duration: a factor must not be evicted (and its
# symbolic object recycled) while another thread is still solving with it.
LOCK = threading.RLock()


def counters() -> dict[str, int]:
    """Snapshot of the global counters.

    Returns
    -------
    dict
        ``analyses``, ``factorizations``, ``solves``, ``solve_columns``,
        ``cache_hits``, ``cache_misses``, ``adjoint_iterations``.

    Example
    -------
    >>> before = counters()["factorizations"]
    """
    with LOCK:
        return asdict(COUNTERS)


def reset_counters() -> None:
    """Set all counters to zero."""
    with LOCK:
        for k in asdict(COUNTERS):
            setattr(COUNTERS, k, 0)


def value_digest(*arrays) -> str:
    """blake2b digest of the dtype, shape and bytes of ``arrays``."""
    h = hashlib.blake2b(digest_size=16)
    for a in arrays:
        a = np.ascontiguousarray(a)
        h.update(f"{a.dtype.str}{a.shape}".encode())
        h.update(a.data)
    return h.hexdigest()


class _FactorCache:
    def __init__(self, maxsize: int = 4, max_symbolic: int = 16):
        self.maxsize = maxsize
        self.max_symbolic = max_symbolic
        self._symbolic: OrderedDict = OrderedDict()
        self._numeric: OrderedDict = OrderedDict()

    def symbolic(self, backend, structure):
        key = (backend, structure.digest)
        with LOCK:
            if key in self._symbolic:
                self._symbolic.move_to_end(key)
                return self._symbolic[key]
            state = backend.init(structure)
            self._symbolic[key] = state
            while len(self._symbolic) > self.max_symbolic:
                self._symbolic.popitem(last=False)
            return state

    def factor(self, backend, structure, values_key: str, assemble):
        """Cached numeric factor; ``assemble()`` builds the CSC matrix on a miss."""
        key = (backend, structure.digest, values_key)
        with LOCK:
            if key in self._numeric:
                COUNTERS.cache_hits += 1
                self._numeric.move_to_end(key)
                return self._numeric[key]
            COUNTERS.cache_misses += 1
            # Evict first: a released factor hands its symbolic object back for reuse.
            self._evict(self.maxsize - 1)
            state = self.symbolic(backend, structure)
            fac = backend.factor(state, assemble())
            self._numeric[key] = fac
            return fac

    def _evict(self, size: int):
        while len(self._numeric) > size:
            _, old = self._numeric.popitem(last=False)
            old.release()

    def clear(self):
        with LOCK:
            self._evict(0)
            self._symbolic.clear()


CACHE = _FactorCache()


def clear_cache() -> None:
    """Drop every cached symbolic analysis and numeric factor."""
    CACHE.clear()


def set_cache_size(maxsize: int) -> None:
    """Set how many numeric factors are kept (LRU, default 4, at least 1)."""
    if maxsize < 1:
        raise ValueError("the factor cache must hold at least one factor")
    with LOCK:
        CACHE.maxsize = int(maxsize)
        CACHE._evict(CACHE.maxsize)
