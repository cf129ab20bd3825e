"""The solver patterns of a mesh topology, built once per topology (shared by every module)."""
from __future__ import annotations

import functools

import numpy as np

from . import linalg


@functools.lru_cache(maxsize=32)
def vertex_pattern(topology) -> linalg.QuaternionPattern:
    """Quaternionic V×V pattern of the 1-ring (E(ρ), Eq. 4.5, and its solves)."""
    return linalg.QuaternionPattern(topology.pattern_rows, topology.pattern_cols, topology.n_vertices)


@functools.lru_cache(maxsize=32)
def diagonal_entries(topology) -> np.ndarray:
    """Index into the pattern of each vertex's diagonal entry (i, i), ordered by vertex."""
    idx = np.flatnonzero(topology.pattern_rows == topology.pattern_cols)
    return idx[np.argsort(topology.pattern_rows[idx])]


@functools.lru_cache(maxsize=32)
def scalar_pattern(topology) -> linalg.SparsePattern:
    """Real V×V pattern of the 1-ring (the cotangent matrix C and the Poisson solve)."""
    n = topology.n_vertices
    return linalg.SparsePattern(topology.pattern_rows, topology.pattern_cols, (n, n))
