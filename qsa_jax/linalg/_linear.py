"""Self-adjoint linear maps applied by host code (or opaque JAX loops) as one JAX primitive.

The derivatives of :func:`solve`, :func:`quaternion_solve`, :func:`laplacian_solve` and
:func:`smallest_eigenpair` are ``jax.custom_jvp`` rules whose tangent maps apply an inverse
(or pseudo-inverse) operator ``S(res)`` to a tangent: a host ``pure_callback`` (a solve with
the cached factor) or a ``lax.while_loop`` (PCG), neither of which JAX can transpose.  They go
through :func:`apply_symmetric`, a primitive that is

* linear in its last operand ``t`` and symmetric (``S^T = S`` in the Euclidean inner product
  of the real arrays), so its transpose is the same primitive: reverse mode (``jax.grad``,
  ``jax.vjp``, ``jax.linear_transpose`` of a ``jax.linearize``) costs one more application
  of ``S``, the backward solve;
* batchable: a batching rule turns ``vmap`` into a primitive whose operator is the
  ``vmap`` of ``S`` (for solves, one multi-column solve when only ``t`` is batched), so
  ``jax.vmap``, ``jax.jacfwd`` and ``jax.jacrev`` of the derivatives work, in any nesting;
* differentiable in ``t`` (it is linear); differentiable in the residuals ``res`` only when
  the operator provides ``res_jvp`` (solves do, which gives Hessian-vector products;
  the eigenpair pseudo-inverse does not and raises ``NotImplementedError``).

This is ``jax.custom_derivatives.linear_call`` with a batching rule (which ``linear_call``
lacks) and a residual JVP.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import jax
import jax.numpy as jnp
from jax.extend.core import Primitive
from jax.interpreters import ad, batching, mlir


class SymmetricOp:
    """Interface of the operators of :func:`apply_symmetric` (hashable, static).

    ``apply(res, t)`` returns ``S(res) t`` (same shape and dtype as ``t``), traceable by JAX;
    ``res_jvp(res, res_dot, t, out)`` (optional) returns ``(dS(res)[res_dot]) t`` given
    ``out = S(res) t``; entries of ``res_dot`` are ``None`` for unperturbed residuals.
    """

    name = "operator"

    def apply(self, res, t):  # pragma: no cover - interface
        raise NotImplementedError

    res_jvp = None


symmetric_p = Primitive("qsa_symmetric_linear")


def apply_symmetric(op: SymmetricOp, res: tuple, t):
    """``op.apply(res, t)``, transposable (to itself), batchable and linear in ``t``."""
    return symmetric_p.bind(*res, t, op=op)


def _impl(*args, op):
    return op.apply(tuple(args[:-1]), args[-1])


def _abstract_eval(*args, op):
    t = args[-1]
    return jax.core.ShapedArray(t.shape, t.dtype)


symmetric_p.def_impl(_impl)
symmetric_p.def_abstract_eval(_abstract_eval)
mlir.register_lowering(symmetric_p, mlir.lower_fun(_impl, multiple_results=False))


def _transpose(ct, *args, op):
    res, t = args[:-1], args[-1]
    if any(ad.is_undefined_primal(r) for r in res):
        raise ValueError(f"{op.name}: the residual operands of a symmetric linear map are not linear inputs")
    if type(ct) is ad.Zero:
        return [None] * len(res) + [ad.Zero(t.aval)]
    return [None] * len(res) + [symmetric_p.bind(*res, ct, op=op)]


ad.primitive_transposes[symmetric_p] = _transpose


def _jvp(primals, tangents, *, op):
    res, t = primals[:-1], primals[-1]
    res_dot, t_dot = tangents[:-1], tangents[-1]
    out = symmetric_p.bind(*res, t, op=op)
    out_dot = None if type(t_dot) is ad.Zero else symmetric_p.bind(*res, t_dot, op=op)
    if any(type(d) is not ad.Zero for d in res_dot):
        if op.res_jvp is None:
            raise NotImplementedError(
                f"{op.name}: derivatives of second and higher order are not implemented "
                "(the tangent map of this operator is not differentiable in its residuals)"
            )
        dots = tuple(None if type(d) is ad.Zero else d for d in res_dot)
        extra = op.res_jvp(res, dots, t, out)
        out_dot = extra if out_dot is None else out_dot + extra
    if out_dot is None:
        out_dot = ad.Zero(jax.core.get_aval(out).to_tangent_aval())
    return out, out_dot


ad.primitive_jvps[symmetric_p] = _jvp


@dataclass(frozen=True)
class _Batched(SymmetricOp):
    """``vmap`` of an operator; ``axes`` are the residuals' batch axes (0 or None), ``t`` at 0."""

    op: Any
    axes: tuple

    @property
    def name(self):
        return self.op.name

    def apply(self, res, t):
        return jax.vmap(lambda r, x: self.op.apply(r, x), in_axes=(self.axes, 0))(tuple(res), t)

    @property
    def res_jvp(self):
        if self.op.res_jvp is None:
            return None

        def jvp(res, dots, t, out):
            # A perturbation has its residual's layout; unperturbed residuals stay None.
            dot_axes = tuple(None if d is None else a for d, a in zip(dots, self.axes))
            f = lambda r, d, x, o: self.op.res_jvp(r, d, x, o)  # noqa: E731
            return jax.vmap(f, in_axes=(self.axes, dot_axes, 0, 0))(tuple(res), tuple(dots), t, out)

        return jvp


def _batch(args, dims, *, op):
    size = next(a.shape[d] for a, d in zip(args, dims) if d is not None)
    moved = [a if d is None else jnp.moveaxis(a, d, 0) for a, d in zip(args, dims)]
    res, t = moved[:-1], moved[-1]
    if dims[-1] is None:
        t = jnp.broadcast_to(t, (size,) + t.shape)
    axes = tuple(None if d is None else 0 for d in dims[:-1])
    return symmetric_p.bind(*res, t, op=_Batched(op, axes)), 0


batching.primitive_batchers[symmetric_p] = _batch
