"""Counters and the LRU cache of symbolic analyses and numeric factors.

Policy
------
* Symbolic analyses are cached per ``(backend, structure)`` (at most 16) and
  reused whenever only the values change.  ``cvxopt.cholmod.numeric``
  overwrites its symbolic object, so there each cached factor owns one: a
  pattern is analysed at most once per cache slot, after which the analyses
  of evicted factors are recycled.
* Numeric factors are cached per ``(backend, structure, digest of the value
  bytes)`` in a small LRU (default 4 in all, at most 2 per structure;
  :func:`set_cache_size`).  A backward pass, or a repeated call with identical
  values, therefore reuses the forward factor.  A new factor of a structure
  that already has its maximum recycles the analysis of that structure's least
  recently used factor, so in steady state a pattern costs at most
  ``per_structure`` analyses in all (one if only one set of values is alive at a
  time), never one per call.  Factors are large (tens of MB at V ~ 40k), hence
  the small defaults.
* Value digests are ``hashlib.sha256`` of the raw input bytes, so a cache hit
  skips even the assembly of the matrix.
* :func:`smallest_eigenpair` keeps (on the host back ends) the last converged
  eigenpairs (LRU of 4, keyed by the problem and the digest of its inputs: an
  identical call is answered without iterating) and, per pattern, the last
  eigenvector with its inputs, the automatic warm start of the next call whose
  values differ little (see :mod:`qsa_jax.linalg._eigen`).
  :func:`clear_cache` drops these too.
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
    eigen_cache_hits: int = 0  # smallest_eigenpair calls answered from the result cache
    warm_starts: int = 0  # smallest_eigenpair calls started from the previous eigenvector
    shift_fallbacks: int = 0  # smallest_eigenpair shifts found not positive definite (default used)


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
        ``cache_hits``, ``cache_misses``, ``adjoint_iterations``,
        ``eigen_cache_hits``, ``warm_starts``.

    Examples
    --------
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
    """SHA-256 digest of the dtype, shape and bytes of ``arrays`` (hardware-accelerated on
    current CPUs: digests run at every eigensolve; docs/aiap.md has the timing)."""
    h = hashlib.sha256()
    for a in arrays:
        a = np.ascontiguousarray(a)
        h.update(f"{a.dtype.str}{a.shape}".encode())
        h.update(a.data)
    return h.hexdigest()


class _FactorCache:
    def __init__(self, maxsize: int = 4, max_symbolic: int = 16, per_structure: int = 2):
        self.maxsize = maxsize
        self.max_symbolic = max_symbolic
        self.per_structure = per_structure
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

    def lookup(self, backend, structure, values_key: str):
        """The cached factor for these values (a cache hit), or None (no factorization, not a miss)."""
        key = (backend, structure.digest, values_key)
        with LOCK:
            fac = self._numeric.get(key)
            if fac is not None:
                COUNTERS.cache_hits += 1
                self._numeric.move_to_end(key)
            return fac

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
            same = [k for k in self._numeric if k[:2] == key[:2]]
            for k in same[: max(0, len(same) - self.per_structure + 1)]:
                self._numeric.pop(k).release()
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


class _EigenCache:
    """Host-side memory of :func:`smallest_eigenpair`: converged results and warm starts."""

    def __init__(self, maxsize: int = 4, max_patterns: int = 8):
        self.maxsize, self.max_patterns = maxsize, max_patterns
        self.results: OrderedDict = OrderedDict()
        self.warm: OrderedDict = OrderedDict()
        self.aliases: OrderedDict = OrderedDict()  # factor key of some values -> key of the factor used for them

    def result(self, key):
        with LOCK:
            if key in self.results:
                self.results.move_to_end(key)
                return self.results[key]
            return None

    def store_result(self, key, value):
        with LOCK:
            self.results[key] = value
            self.results.move_to_end(key)
            while len(self.results) > self.maxsize:
                self.results.popitem(last=False)

    def last(self, key):
        with LOCK:
            return self.warm.get(key)

    def store_last(self, key, value):
        with LOCK:
            self.warm[key] = value
            self.warm.move_to_end(key)
            while len(self.warm) > self.max_patterns:
                self.warm.popitem(last=False)

    def alias(self, key, target=None, max_uses: int | None = None):
        """Record (``target`` given) or look up the factor key that stands in for ``key``.

        A lookup counts as a use; after ``max_uses`` uses (set when recording) the alias is
        dropped and None returned, so that the caller factors the actual values.
        """
        with LOCK:
            if target is None:
                entry = self.aliases.get(key)
                if entry is None:
                    return None
                entry[1] += 1
                if entry[2] is not None and entry[1] > entry[2]:
                    del self.aliases[key]
                    return None
                return entry[0]
            self.aliases[key] = [target, 0, max_uses]
            while len(self.aliases) > 4 * self.max_patterns:
                self.aliases.popitem(last=False)
            return target

    def clear(self):
        with LOCK:
            self.results.clear()
            self.warm.clear()
            self.aliases.clear()


CACHE = _FactorCache()
EIGEN = _EigenCache()


def clear_cache() -> None:
    """Drop every cached symbolic analysis, numeric factor, eigenpair and warm start."""
    CACHE.clear()
    EIGEN.clear()


def set_cache_size(maxsize: int, per_structure: int | None = None) -> None:
    """Set how many numeric factors are kept.

    Parameters
    ----------
    maxsize : int
        Numeric factors kept in all (LRU, default 4, at least 1).
    per_structure : int, optional
        Factors kept per structure (pattern and triangle), default 2, at least 1:
        a new factor beyond it recycles the analysis of the structure's least
        recently used one instead of analysing the pattern again.
    """
    if maxsize < 1:
        raise ValueError("the factor cache must hold at least one factor")
    if per_structure is not None and per_structure < 1:
        raise ValueError("per_structure must be at least 1")
    with LOCK:
        CACHE.maxsize = int(maxsize)
        if per_structure is not None:
            CACHE.per_structure = int(per_structure)
        CACHE._evict(CACHE.maxsize)
