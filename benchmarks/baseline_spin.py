"""Baseline spin transformation in plain NumPy/SciPy + CHOLMOD (cvxopt.cholmod), for benchmarks.

Written independently of ``qsa_jax`` (it imports nothing from it); the only shared code is the
independent NumPy/SciPy assembly in ``benchmarks/_reference.py`` (E(ρ) in real form, the cotangent
matrix, face and vertex areas). It does what Crane's SpinXForm and most published codes do, with
the project's conventions (thesis Sec. 4.5–4.6, ``errata.md``):

1. ρ per vertex, normalised by removing its area-weighted mean (``Σ m_i ρ_i / Σ m_i``, m the
   barycentric vertex areas).
2. E(ρ) (Eq. 4.5) in REAL 4V×4V form (``_reference.spin_matrix``), its lower triangle handed to
   CHOLMOD; ``A = E + τ M`` with ``τ = 1e-8 mean(diag E) / mean(m)`` (only makes the singular
   E factorable) is factored ONCE (``cholmod.symbolic`` + ``cholmod.numeric``, supernodal LLᵀ).
3. Plain inverse iteration for the generalised problem ``E λ = γ M λ`` (``M = M_V ⊗ I₄``):
   ``x ← A⁻¹ M x``, M-normalised, Rayleigh quotient γ, until the relative residual
   ``‖Eλ − γMλ‖_{M⁻¹} / (‖λ‖_M · max(|γ|, 1/Σm))`` ≤ tol (1e-10; the definition used by
   ``qsa_jax.linalg.smallest_eigenpair``), or for a fixed number of iterations
   (``fixed_iterations=3`` is what Crane's C++ does; unconverged on bumpy ρ). The residual is
   evaluated afresh (E x, no recurrence) every iteration; if it stops falling (its rounding floor
   lies above tol, as on Igea) the iteration stops there and says so (``stalled``).
   Start: a fixed-seed Gaussian random vector. Gauge: λ is right-multiplied by the unit
   quaternion that makes ``Σ m_i λ_i`` real positive (otherwise the output is rotated by an
   arbitrary rotation, since ``λ ↦ λq`` rotates every transformed edge by q).
4. Edges transformed by Eq. (4.6),
   ``ẽ_ij = ⅓ λ̄_i e λ_i + ⅙ λ̄_i e λ_j + ⅙ λ̄_j e λ_i + ⅓ λ̄_j e λ_j``, ``e = f_j − f_i``.
5. Poisson (4.8): ``C f̃ = b`` with the PSD cotangent matrix C (``C_ij = −w_ij``) and
   ``b_i = −Σ_j w_ij ẽ_ij`` (normal equations of Eq. 4.7); b centred, vertex 0 pinned
   (f̃_0 = 0), C with row/column 0 deleted factored by CHOLMOD.
6. Placement: the input's area-weighted centroid and total area.

:class:`SpinBaseline` keeps the per-mesh data (cotan matrix, the Poisson factor, the symbolic
analysis of E: CHOLMOD refactors in place for a new ρ) for repeated ρ on one mesh;
:func:`spin_transform` is the one-shot version (everything from scratch). Both return a dict with
``vertices``, ``lam``, ``eigenvalue``, ``iterations``, ``residual`` and ``times`` (seconds per
stage: ``assemble`` (E in real form + the CHOLMOD matrix), ``analyse`` (cholmod.symbolic of E),
``factor`` (cholmod.numeric of E), ``eigen`` (the inverse iterations), ``edges``,
``poisson_factor`` (cotan matrix + its CHOLMOD factor; 0 when cached), ``poisson`` (solve),
``place``, ``total``), ``converged``, ``stalled`` and ``history`` (residual per iteration).

Command line::

    python benchmarks/baseline_spin.py ../shared/data/crane_spot.obj
    python benchmarks/baseline_spin.py ../shared/data/crane_spot.obj --fixed-iterations 3

The second form also runs the converged solve and prints how far the 3-iteration result is from
it (max vertex distance / radius, radius = max distance of the input from its centroid).
"""

from __future__ import annotations

import argparse
import contextlib
import importlib.util
import sys
import time
from pathlib import Path

import numpy as np
import scipy.sparse as sp

HERE = Path(__file__).resolve().parent

__all__ = ["SpinBaseline", "spin_transform", "bump_rho", "unit_radius", "load_vertices_faces",
           "max_relative_distance", "true_residual", "radius"]


def _load_reference():
    spec = importlib.util.spec_from_file_location("qsa_reference", HERE / "_reference.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


ref = _load_reference()


# --- quaternions (w, x, y, z), Hamilton product ------------------------------------------------


def _qmul(p, q):
    pw, px, py, pz = p[..., 0], p[..., 1], p[..., 2], p[..., 3]
    qw, qx, qy, qz = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    return np.stack(
        [
            pw * qw - px * qx - py * qy - pz * qz,
            pw * qx + px * qw + py * qz - pz * qy,
            pw * qy - px * qz + py * qw + pz * qx,
            pw * qz + px * qy - py * qx + pz * qw,
        ],
        axis=-1,
    )


def _qconj(q):
    return q * np.array([1.0, -1.0, -1.0, -1.0])


# --- CHOLMOD (cvxopt) ---------------------------------------------------------------------------


@contextlib.contextmanager
def _cholmod_options():
    from cvxopt import cholmod

    saved = dict(cholmod.options)
    cholmod.options.update(supernodal=2, postorder=True)  # supernodal LLᵀ (fails if not PD)
    try:
        yield cholmod
    finally:
        cholmod.options.clear()
        cholmod.options.update(saved)


def _to_cvxopt_lower(rows, cols, data, n):
    from cvxopt import matrix, spmatrix

    return spmatrix(matrix(data), matrix(rows), matrix(cols), (n, n), "d")


def _cholmod_solve(factor, b):
    from cvxopt import cholmod, matrix

    x = matrix(np.asfortranarray(b, dtype=np.float64))
    cholmod.solve(factor, x)
    return np.array(x).reshape(b.shape)


def _dot(x, y):
    """x·y without BLAS: NumPy's and cvxopt's two OpenBLAS thread pools oversubscribe 2 cores, and a
    threaded ddot (x @ y, np.dot) of 12k entries then took 7–15 ms instead of microseconds."""
    return float(np.einsum("i,i->", x, y))


class _Clock:
    def __init__(self):
        self.times = {}
        self._t = time.perf_counter()

    def lap(self, name):
        now = time.perf_counter()
        self.times[name] = self.times.get(name, 0.0) + now - self._t
        self._t = now


# --- the baseline -------------------------------------------------------------------------------


class SpinBaseline:
    """Spin transformations of one mesh (V: (n, 3) float, F: (f, 3) int, counter-clockwise).

    The cotangent matrix, its pinned CHOLMOD factor and the symbolic analysis of E are built on
    the first call and reused for later ρ (``cache=False`` rebuilds them every call).
    """

    def __init__(self, V, F, *, cache: bool = True):
        self.V = np.ascontiguousarray(V, dtype=np.float64)
        self.F = np.ascontiguousarray(F, dtype=np.int64)
        self.cache = cache
        self.mass = ref.vertex_areas(self.V, self.F)
        self.area = float(ref.face_areas(self.V, self.F).sum())
        self.centroid = (self.mass[:, None] * self.V).sum(0) / self.mass.sum()
        self._poisson = None  # (edges i<j, weights w_ij, factor of C[1:, 1:])
        self._e_layout = None  # (rows, cols, keep, diag) of E's lower triangle
        self._e_factor = None  # CHOLMOD factor of E + τM (refactored in place per ρ)

    # -- per-mesh data ---------------------------------------------------------------------------
    def _poisson_data(self):
        if self._poisson is not None and self.cache:
            return self._poisson
        n = len(self.V)
        C = ref.cotan_laplacian(self.V, self.F).tocoo()
        upper = C.row < C.col
        edges = np.stack([C.row[upper], C.col[upper]], 1)
        weights = -C.data[upper]  # w_ij = ½ (cot α + cot β)
        Cp = C.tocsr()[1:, 1:].tocoo()  # pin vertex 0
        low = Cp.row >= Cp.col
        A = _to_cvxopt_lower(Cp.row[low].astype(np.int64), Cp.col[low].astype(np.int64), Cp.data[low], n - 1)
        with _cholmod_options() as cholmod:
            factor = cholmod.symbolic(A, uplo="L")
            cholmod.numeric(A, factor)
        self._poisson = (edges, weights, factor)
        return self._poisson

    def _spin_lower(self, E, tau):
        """E + τM (lower triangle) as a cvxopt spmatrix; the CSR layout is the same for every ρ."""
        from cvxopt import matrix

        n = E.shape[0]
        if self._e_layout is None or not self.cache:
            # Once per mesh: a cvxopt skeleton of the lower triangle, and where each kept CSR
            # entry lands in its column-compressed storage (so a new ρ is one gather, no sort).
            rows = np.repeat(np.arange(n, dtype=np.int64), np.diff(E.indptr))
            cols = E.indices.astype(np.int64)
            keep = np.flatnonzero(rows >= cols)
            skeleton = _to_cvxopt_lower(rows[keep], cols[keep], np.arange(len(keep), dtype=np.float64), n)
            order = keep[np.array(skeleton.V).ravel().astype(np.int64)]  # CSR position of each CCS slot
            diag_rows = np.flatnonzero(rows[order] == cols[order])
            self._e_layout = (skeleton, order, diag_rows, rows[order][diag_rows])
        skeleton, order, diag_slots, diag_index = self._e_layout
        data = E.data[order]
        data[diag_slots] += tau * np.repeat(self.mass, 4)[diag_index]
        skeleton.V = matrix(data)
        return skeleton

    # -- one transformation ----------------------------------------------------------------------
    def transform(self, rho, *, tol: float = 1e-10, max_iter: int = 2000, fixed_iterations: int | None = None,
                  seed: int = 0, snapshot_at: int | None = None, time_limit: float | None = None,
                  stall_window: int | None = 5, x0=None) -> dict:
        """Spin-transform by the per-vertex potential ρ; see the module docstring.

        ``snapshot_at=k`` also finishes the transformation (edges, Poisson, placement) on the k-th
        iterate and returns it as ``snapshot`` (vertices, residual, ``s``: the wall time a run
        stopped after k iterations would have taken). That work is left out of the converged
        run's times, except the Poisson factor, which both need once.

        ``x0`` ((V, 4), e.g. the previous λ in an optimisation loop) replaces the random start.

        ``time_limit`` (seconds of inverse iteration) stops an unconverged iteration early instead
        of raising; the result then has ``converged=False``. ``stall_window=k`` stops (also with
        ``converged=False, stalled=True``, no error) when the residual has not fallen below 0.99×
        its best value for k iterations: it sits on its rounding floor, above ``tol`` (on Igea the
        evaluated residual of any float64 λ is ≈ 1.3e-10, since |E| ≫ γM there). ``history`` lists
        the residual after every iteration.
        """
        t_start = time.perf_counter()
        clock = _Clock()
        V, F, m = self.V, self.F, self.mass
        n = len(V)
        rho = np.asarray(rho, dtype=np.float64)
        rho = rho - (m * rho).sum() / m.sum()  # area-weighted mean removed

        # 1. assemble E (real form) and the matrix handed to CHOLMOD
        E = ref.spin_matrix(V, F, rho)  # 4V × 4V CSR
        mr = np.repeat(m, 4)
        tau = 1e-8 * E.diagonal().mean() / m.mean()
        A = self._spin_lower(E, tau)
        clock.lap("assemble")

        # 2. factor A = E + τM once
        with _cholmod_options() as cholmod:
            if self._e_factor is None or not self.cache:
                self._e_factor = cholmod.symbolic(A, uplo="L")
                clock.lap("analyse")
            else:
                clock.times["analyse"] = 0.0
            cholmod.numeric(A, self._e_factor)  # in place: reuses the symbolic analysis
        factor = self._e_factor
        clock.lap("factor")

        # 3. inverse iteration for E λ = γ M λ
        if x0 is None:
            x = np.random.default_rng(seed).standard_normal(4 * n)
        else:
            x = np.array(x0, dtype=np.float64).ravel()
        x /= np.sqrt(_dot(x, mr * x))
        floor = 1.0 / m.sum()
        it, res, gamma = 0, np.inf, np.nan
        limit = fixed_iterations if fixed_iterations is not None else max_iter
        snapshot, snapshot_s, poisson_factor_s = None, 0.0, 0.0
        history, stalled = [], False
        t_iter = time.perf_counter()
        while it < limit:
            x = _cholmod_solve(factor, mr * x)
            x /= np.sqrt(_dot(x, mr * x))
            Ex = E @ x
            gamma = _dot(x, Ex)
            r = Ex - gamma * mr * x
            res = np.sqrt(_dot(r, r / mr)) / max(abs(gamma), floor)
            it += 1
            history.append(float(res))
            if it == snapshot_at:
                t0 = time.perf_counter()
                verts, _, stimes = self._finish(x)
                poisson_factor_s = stimes["poisson_factor"]
                snapshot_s = time.perf_counter() - t0
                snapshot = dict(vertices=verts, residual=float(res), iterations=it,
                                s=time.perf_counter() - t_start)
            if fixed_iterations is None and res <= tol:
                break
            if time_limit is not None and time.perf_counter() - t_iter - snapshot_s > time_limit:
                break
            if (fixed_iterations is None and stall_window and it > stall_window
                    and min(history[-stall_window:]) > 0.99 * min(history[:-stall_window])):
                stalled = True
                break
        converged = bool(res <= tol)
        if fixed_iterations is None and not converged and time_limit is None and not stalled:
            raise RuntimeError(f"inverse iteration: residual {res:.3g} > {tol:g} after {it} iterations")
        clock.lap("eigen")
        clock.times["eigen"] -= snapshot_s

        # 4.–6. edges, Poisson, placement
        out, lam, stimes = self._finish(x)
        stimes["poisson_factor"] += poisson_factor_s
        times = clock.times
        times.update(stimes)
        times["total"] = sum(times.values())
        return dict(vertices=out, lam=lam, eigenvalue=float(gamma), iterations=it, residual=float(res),
                    times=times, rho=rho, snapshot=snapshot, converged=converged, stalled=stalled,
                    history=history)

    def _finish(self, x):
        """Gauge, transformed edges (Eq. 4.6), Poisson solve and placement for the real-form λ."""
        clock = _Clock()
        V, F, m = self.V, self.F, self.mass
        n = len(V)
        lam = x.reshape(n, 4)
        s = (m[:, None] * lam).sum(0)  # gauge: Σ m λ real positive
        lam = _qmul(lam, _qconj(s) / np.linalg.norm(s))

        # transformed edges and the Poisson right-hand side b_i = −Σ_j w_ij ẽ_ij
        poisson_t0 = time.perf_counter()
        edges, w, cfactor = self._poisson_data()
        poisson_factor_s = time.perf_counter() - poisson_t0
        i, j = edges[:, 0], edges[:, 1]
        e = np.zeros((len(edges), 4))
        e[:, 1:] = V[j] - V[i]
        li, lj = lam[i], lam[j]
        ci, cj = _qconj(li), _qconj(lj)
        et = (_qmul(_qmul(ci, e), li) + _qmul(_qmul(cj, e), lj)) / 3.0 + (
            _qmul(_qmul(ci, e), lj) + _qmul(_qmul(cj, e), li)) / 6.0
        et = w[:, None] * et[:, 1:]
        b = np.zeros((n, 3))
        np.add.at(b, i, -et)
        np.add.at(b, j, et)
        clock.lap("edges")
        clock.times["edges"] -= poisson_factor_s
        clock.times["poisson_factor"] = poisson_factor_s

        # Poisson solve, vertex 0 pinned
        b -= b.mean(0)
        f = np.zeros((n, 3))
        f[1:] = _cholmod_solve(cfactor, b[1:])
        clock.lap("poisson")

        # placement: input centroid and total area
        mt = ref.vertex_areas(f, F)
        centred = f - (mt[:, None] * f).sum(0) / mt.sum()
        scale = np.sqrt(self.area / ref.face_areas(f, F).sum())
        out = self.centroid + scale * centred
        clock.lap("place")
        return out, lam, clock.times


def spin_transform(V, F, rho, **kwargs) -> dict:
    """One-shot baseline: everything (cotan factor, E analysis) from scratch."""
    return SpinBaseline(V, F, cache=False).transform(rho, **kwargs)


# --- helpers shared with the benchmark ----------------------------------------------------------


def unit_radius(V, F) -> np.ndarray:
    """V centred at its area-weighted centroid and scaled to max distance 1 (as SpinXForm loads meshes)."""
    m = ref.vertex_areas(V, F)
    X = V - (m[:, None] * V).sum(0) / m.sum()
    return X / np.linalg.norm(X, axis=1).max()


def bump_rho(V, F, amplitude: float = 4.0, frequency: float = 5.0, rotation=None) -> np.ndarray:
    """ρ = a sin(kx) sin(ky) sin(kz) of the coordinates about the area-weighted centroid at unit
    radius, optionally rotated first (``rotation``: 3×3; the same bump pattern, turned)."""
    X = unit_radius(V, F)
    if rotation is not None:
        X = X @ np.asarray(rotation).T
    return amplitude * np.sin(frequency * X[:, 0]) * np.sin(frequency * X[:, 1]) * np.sin(frequency * X[:, 2])


def radius(V, F) -> float:
    m = ref.vertex_areas(V, F)
    c = (m[:, None] * V).sum(0) / m.sum()
    return float(np.linalg.norm(V - c, axis=1).max())


def max_relative_distance(X, Y, scale) -> dict:
    """max ‖X_i − Y_i‖ / scale, raw and after the best rotation about the common centroid."""
    raw = float(np.linalg.norm(X - Y, axis=1).max() / scale)
    cx, cy = X.mean(0), Y.mean(0)
    u, _, vt = np.linalg.svd((Y - cy).T @ (X - cx))
    d = np.sign(np.linalg.det(u @ vt))
    R = u @ np.diag([1.0, 1.0, d]) @ vt  # rotation taking X − cx onto Y − cy
    aligned = (X - cx) @ R.T + cy
    return {"raw": raw, "procrustes": float(np.linalg.norm(aligned - Y, axis=1).max() / scale)}


def true_residual(V, F, rho, lam) -> float:
    """``‖Eλ − γMλ‖_{M⁻¹} / (‖λ‖_M max(|γ|, 1/Σm))`` evaluated afresh (γ = Rayleigh quotient), with
    E(ρ) in real form from ``_reference.py`` (ρ as used, i.e. already normalised); λ: (V, 4)."""
    m = ref.vertex_areas(V, F)
    mr = np.repeat(m, 4)
    x = np.asarray(lam, dtype=np.float64).ravel()
    Ex = ref.spin_matrix(V, F, rho) @ x
    xm = _dot(x, mr * x)
    gamma = _dot(x, Ex) / xm
    r = Ex - gamma * mr * x
    return float(np.sqrt(_dot(r, r / mr)) / (np.sqrt(xm) * max(abs(gamma), 1.0 / m.sum())))


def load_vertices_faces(path):
    """Vertices and faces, keeping the file's vertex order (no UV-seam splitting)."""
    import trimesh

    mesh = trimesh.load(path, process=False, maintain_order=True, force="mesh")
    return np.asarray(mesh.vertices, dtype=np.float64), np.asarray(mesh.faces, dtype=np.int64)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("mesh", type=Path)
    parser.add_argument("--fixed-iterations", type=int, default=None,
                        help="run this many inverse iterations (Crane's C++: 3) and compare with converged")
    parser.add_argument("--tol", type=float, default=1e-10)
    args = parser.parse_args(argv)
    V, F = load_vertices_faces(args.mesh)
    V = unit_radius(V, F)  # as the benchmark does: ρ then has the same strength on every mesh
    rho = bump_rho(V, F)
    print(f"{args.mesh.name}: V={len(V)} F={len(F)}")
    solver = SpinBaseline(V, F)
    conv = solver.transform(rho, tol=args.tol, time_limit=600.0)
    state = "converged" if conv["converged"] else ("stalled at its rounding floor" if conv["stalled"] else "stopped")
    print(f"{state}: {conv['iterations']} iterations, residual {conv['residual']:.2e}, "
          f"gamma {conv['eigenvalue']:.6g}")
    print("  " + "  ".join(f"{k} {v:.3f}s" for k, v in conv["times"].items()))
    if args.fixed_iterations is not None:
        fixed = spin_transform(V, F, rho, fixed_iterations=args.fixed_iterations)  # from scratch
        d = max_relative_distance(fixed["vertices"], conv["vertices"], radius(V, F))
        print(f"{args.fixed_iterations} iterations: residual {fixed['residual']:.2e}; max vertex distance to "
              f"converged / radius: {d['raw']:.3e} (after rotation {d['procrustes']:.3e})")
        print("  " + "  ".join(f"{k} {v:.3f}s" for k, v in fixed["times"].items()))
    return 0


if __name__ == "__main__":
    sys.exit(main())
