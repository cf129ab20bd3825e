"""Named exceptions of :mod:`qsa_jax.linalg`.

Outside ``jax.jit`` these are raised as they are.  Inside a jitted function an
error raised on the host (inside ``jax.pure_callback``) reaches the caller as
``jax.errors.JaxRuntimeError`` whose message starts with the class name below;
JAX's callback machinery wraps host exceptions and offers no way around it.
"""


class FactorizationError(RuntimeError):
    """A sparse Cholesky/LU factorization failed (matrix not positive definite)."""


class ConvergenceError(RuntimeError):
    """An iterative method (LOBPCG, inverse iteration, PCG) did not reach its tolerance."""


class ConvergenceWarning(RuntimeWarning):
    """Issued instead of :class:`ConvergenceError` when ``on_fail="warn"``."""
