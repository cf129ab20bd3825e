"""Operators of the pure-JAX path: Hermitian-part matvec and diagonal from COO entries."""
from __future__ import annotations

import jax
import jax.numpy as jnp


def coo_matvec(rows, cols, entries, x, n: int):
    """``(A + A^H) x / 2`` for COO ``entries`` at ``(rows, cols)``; ``x`` of shape (n, k)."""
    e = entries[:, None]
    y = jax.ops.segment_sum(e * x[cols], rows, n) + jax.ops.segment_sum(e.conj() * x[rows], cols, n)
    return 0.5 * y


def coo_diagonal(rows, cols, entries, n: int):
    """Real diagonal of the Hermitian part (duplicates summed)."""
    d = jnp.where(rows == cols, jnp.real(entries), 0.0)
    return jax.ops.segment_sum(d, rows, n)
