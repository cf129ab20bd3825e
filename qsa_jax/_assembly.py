"""Scatter per-face local matrices into a mesh's fixed V×V sparsity pattern.

The pattern (and the map from face corner pairs into it) is computed once per topology on the
host (:class:`qsa_jax.mesh.Topology`); inside ``jit`` only the values are summed, so a new
potential or new vertex positions cost no re-tracing and no sorting.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np
from jax.experimental import sparse

from .mesh import Topology


def edge_vectors(vertices, faces) -> jax.Array:
    """``e[t, c] = f[t, c+2] − f[t, c+1]``: the edge opposite corner ``c`` (counter-clockwise)."""
    p = vertices[faces]
    return p[:, [2, 0, 1]] - p[:, [1, 2, 0]]


def scatter_local(topology: Topology, local: jax.Array) -> jax.Array:
    """Sum local matrices ``local[t, a, b, ...]`` into the pattern entry (faces[t,a], faces[t,b])."""
    F = topology.n_faces
    flat = local.reshape((F * 9,) + local.shape[3:])
    return jax.ops.segment_sum(
        flat, topology.corner_pairs.reshape(-1), num_segments=len(topology.pattern_rows)
    )


def scalar_bcoo(topology: Topology, values: jax.Array) -> sparse.BCOO:
    """A V×V BCOO matrix from values on the topology's pattern."""
    return sparse.BCOO((values, _scalar_indices(topology)), shape=(topology.n_vertices,) * 2,
                       indices_sorted=True, unique_indices=True)


@functools.lru_cache(maxsize=32)
def _scalar_indices(topology: Topology) -> jax.Array:
    return jnp.asarray(np.stack([topology.pattern_rows, topology.pattern_cols], 1))


def block_indices(rows: np.ndarray, cols: np.ndarray, size: int) -> np.ndarray:
    """Indices of the ``size × size`` blocks at block positions (rows, cols), block-major."""
    a, b = np.meshgrid(np.arange(size), np.arange(size), indexing="ij")
    r = (size * rows[:, None] + a.ravel()[None]).ravel()
    c = (size * cols[:, None] + b.ravel()[None]).ravel()
    return np.stack([r, c], 1)


@functools.lru_cache(maxsize=32)
def pattern_block_indices(topology: Topology, size: int) -> jax.Array:
    """Device indices of the size×size blocks on the V×V pattern (cached per topology)."""
    return jnp.asarray(block_indices(topology.pattern_rows, topology.pattern_cols, size))
