"""Fitting benchmark: steps and time to tolerance for each solver of ``fit_curvature_potential``.

Round trips on shared meshes (wolf0, 4.3k vertices; blub, 7.1k): a target is made by
``spin_transform(source, ρ_true)`` with a smooth ρ_true, and each solver fits it from the
Eq. 3.6 initial guess: Newton's method on (ρ, λ) jointly (``newton=True``, the default path),
and the optimistix least-squares solvers alone (``newton=False``). The first-order baseline, measured in the same run, is optax Adam on the
same loss (learning rate tuned on the smaller mesh). Reported per solver: steps, loss
evaluations, wall time, the distance reached, and the wall time to reach each of the
milestones 1e-2 … 1e-6 (from the loss history; "—" if never reached), with the ratio to
Adam's time for the same milestone. Each solver has a step budget (Newton 20, LM 20, GN 8,
BFGS 60 evaluations; Adam a time budget), so the table compares the speed of the descent, not who
was given more time.

``--unreachable``: targets that no spin transformation reaches, fitted to a stationary point
(unit radius): spot → a Crane-convention target (``generalized=False, normalize="none"``, fitted
with the default options), spot + Gaussian noise (1e-3 and 1e-2 of the radius), wolf0 → wolf1
(another pose) and blub → a model-mismatch target. Per case, after a warm-up that compiles the
shared pieces on that mesh: the library's default path (joint Newton, then the reduced
Gauss–Newton ``newton_cg``), ``newton_cg`` without Newton, the all-at-once sparse Gauss–Newton
after Newton, Levenberg–Marquardt after Newton (``--solvers`` picks rows) and optax Adam with a
time budget, all from the same start (the library's ``init="auto"``: Eq. 3.6, or where it is
noise the closest of its smoothings and ρ = 0), in the same run; distance, gradient ratio (``‖∇_ρ f‖``
end / start), stationarity (ratio ≤ 1e-4), steps, seconds and their ratio to the first row,
factorisations and solves (linalg counters). ``--compare-shift`` follows each ``newton_cg`` row
with the same fit without its shifted trial eigensolves (``shifted_trials=False``).

``--other-faces``: correspondence-free fitting (``loss="chamfer"``) to targets with other
faces or none: spot → the Crane-made target remeshed by gpytoolbox ``remesh_botsch`` (mean
edge length), spot → 20k area-weighted samples of it (seed 0), an icosphere (level 5) → blub.
Per case: the library (ICP loop, sparse Gauss–Newton on each assignment), the old BFGS path
(``solver="bfgs"``) and optax Adam on ``chamfer_distance`` for as long as the library took;
the Chamfer distance, gradient ratio, and trimesh-proximity distances target→fit and
fit→target (with the true shape's own, for the remesh), relative to the target's RMS radius.

Usage: python benchmarks/bench_fit.py [--quick] [--tol 1e-6] [--meshes tosca_wolf0.off ...]
       python benchmarks/bench_fit.py --unreachable [--cases spot_crane ...] [--budget 120]
                                      [--solvers newton_cg sparse_gauss_newton ...]
                                      [--compare-shift]
       python benchmarks/bench_fit.py --other-faces [--cases spot_remesh ...] [--max-steps 50]
Writes benchmarks/results/bench_fit.json (bench_fit_unreachable.json, bench_fit_other_faces.json).
"""

from __future__ import annotations

import argparse
import contextlib
import functools
import os
import time

import jax
import jax.numpy as jnp
import numpy as np
import optax

import qsa_jax as qsa
from qsa_jax.fit import _joint_newton, half_density_potential
from qsa_jax.geometry import procrustes_align

from _common import DATA, machine, shared_mesh, unit_radius, write_results


def unit(mesh):
    """Centred at the vertex mean, largest coordinate magnitude 1 (as the recorded runs)."""
    v = np.asarray(mesh.vertices)
    c = v.mean(0)
    return mesh.with_vertices((v - c) / np.abs(v - c).max())


def problem(name):
    source = unit(qsa.load_mesh(DATA / name))
    x, y, z = np.asarray(source.vertices).T
    rho_true = 1.5 * (np.sin(2 * x) * np.cos(3 * y) + 0.5 * z)
    return source, qsa.spin_transform(source, rho_true).mesh


def adam(source, target, tol, budget_s, lr, marks=None):
    """optax Adam on the same similarity-invariant loss, from the same initial guess; the
    times to ``marks`` (default :data:`MILESTONES`)."""
    w = qsa.geometry.vertex_areas(target)
    y = target.vertices

    def loss(rho):
        x = qsa.spin_transform(source, rho).vertices
        _, (s, r, t) = procrustes_align(jax.lax.stop_gradient(x), y, w)
        aligned = s * x @ r.T + t
        wn = w / jnp.sum(w)
        scale = jnp.sum(wn[:, None] * (y - wn @ y) ** 2)
        return 0.5 * jnp.sum(wn[:, None] * (aligned - y) ** 2) / scale

    step_fn = jax.jit(jax.value_and_grad(loss))
    opt = optax.adam(lr)
    rho = half_density_potential(source, target)
    state = opt.init(rho)
    start, steps, best = time.perf_counter(), 0, np.inf
    history = []
    while time.perf_counter() - start < budget_s:
        value, grad = step_fn(rho)
        best = min(best, float(np.sqrt(2 * value)))
        steps += 1
        history.append((steps, time.perf_counter() - start, float(value)))
        if best <= tol:
            break
        updates, state = opt.update(grad, state)
        rho = optax.apply_updates(rho, updates)
    return dict(solver="adam (baseline)", steps=steps, evaluations=steps,
                seconds=time.perf_counter() - start, distance=best, reached=best <= tol,
                milestones=milestones(history, marks or MILESTONES))


OTHER_FACES = ("spot_remesh", "spot_cloud", "ico_blub")
MILESTONES = (1e-2, 1e-3, 1e-4, 1e-5, 1e-6)
STEPS = {"newton": 20, "levenberg_marquardt": 20, "gauss_newton": 8, "bfgs": 60}


def milestones(history, marks=MILESTONES):
    """Seconds until the distance sqrt(2·loss) first fell to each milestone (None if never)."""
    out = {}
    for m in marks:
        hit = [s for _, s, loss in history if np.sqrt(2 * loss) <= m]
        out[f"{m:.0e}"] = hit[0] if hit else None
    return out


def run_solver(source, target, solver, tol, max_steps):
    options = dict(newton=True) if solver == "newton" else dict(solver=solver, newton=False)
    start = time.perf_counter()
    fit = qsa.fit_curvature_potential(source, target, max_steps=max_steps,
                                      tol=tol * 1e-2, atol=tol * 1e-4, **options)
    seconds = time.perf_counter() - start
    return dict(solver=solver, steps=fit.steps, evaluations=len(fit.history), seconds=seconds,
                distance=fit.distance, reached=fit.distance <= tol, converged=fit.converged,
                milestones=milestones(fit.history))


LARGE_MARKS = (1e-4, 1e-6, 1e-8, 1e-10)


def large_round_trip(adam_lr=0.05, lm_steps=2):
    """The 13.9k-vertex round trip: the closed bunny loop-subdivided once (trimesh), unit radius
    (max |v − mean| = 1), ρ = 2.5 sin(2.5x) cos(2y + 0.5z), the target its default spin
    transformation. The library's default fit first, as a user's first call (its compilation
    included), then a second fit of another ρ (0.8 ρ) in the same process; baselines in the
    same run: optax Adam for as long as the first fit took, Levenberg–Marquardt alone for
    ``lm_steps`` steps, and one plain spin transformation as the unit."""
    import trimesh

    if not (DATA / "stanford_bunny_closed.off").exists():
        print(f"skipped: {DATA / 'stanford_bunny_closed.off'} does not exist")
        return 0
    bunny = qsa.load_mesh(DATA / "stanford_bunny_closed.off")
    v, f = trimesh.remesh.subdivide_loop(np.asarray(bunny.vertices), np.asarray(bunny.faces),
                                         iterations=1)
    v = v - v.mean(0)
    source = qsa.Mesh(v / np.linalg.norm(v, axis=1).max(), f)
    x, y, z = np.asarray(source.vertices).T
    rho = 2.5 * np.sin(2.5 * x) * np.cos(2 * y + 0.5 * z)
    results = {**machine(), "V": source.n_vertices, "rho_range": [float(rho.min()), float(rho.max())],
               "rows": []}
    print(f"machine {machine()}\n13.9k round trip: V={source.n_vertices}, ρ in "
          f"[{rho.min():.2f}, {rho.max():.2f}]", flush=True)
    targets = [qsa.spin_transform(source, r).mesh for r in (rho, 0.8 * rho)]
    start = time.perf_counter()
    qsa.spin_transform(source, 0.9 * rho, warm_start=False).vertices.block_until_ready()
    unit_s = time.perf_counter() - start
    rows = []
    for label, target in (("library, first call", targets[0]), ("library, again (0.8 ρ)", targets[1])):
        start = time.perf_counter()
        fit = qsa.fit_curvature_potential(source, target)
        seconds = time.perf_counter() - start
        rows.append(dict(solver=label, steps=fit.steps, seconds=seconds, distance=fit.distance,
                         fit_solver=fit.solver, milestones=milestones(fit.history, LARGE_MARKS)))
    rows.append(adam(source, targets[0], 1e-10, rows[0]["seconds"], lr=adam_lr,
                     marks=LARGE_MARKS))
    start = time.perf_counter()
    fit = qsa.fit_curvature_potential(source, targets[0], newton=False, max_steps=lm_steps,
                                      solver="levenberg_marquardt")
    rows.append(dict(solver=f"levenberg_marquardt ({lm_steps} steps)", steps=fit.steps,
                     seconds=time.perf_counter() - start, distance=fit.distance,
                     milestones=milestones(fit.history, LARGE_MARKS)))
    keys = [f"{m:.0e}" for m in LARGE_MARKS]
    print(f"plain spin transformation (the unit): {unit_s:.2f}s")
    print(f"{'solver':28s} {'steps':>5s} {'seconds':>8s} {'× spin':>7s} {'distance':>9s} | "
          + " ".join(f"{'t(' + k + ')':>9s}" for k in keys))
    fmt = lambda v, f: "—" if v is None else format(v, f)  # noqa: E731
    for r in rows:
        r["times_spin"] = r["seconds"] / unit_s
        print(f"{r['solver']:28s} {r['steps']:5d} {r['seconds']:8.1f} {r['times_spin']:7.1f} "
              f"{r['distance']:9.2e} | " + " ".join(f"{fmt(r['milestones'][k], '.1f'):>9s}"
                                                   for k in keys))
    results.update(rows=rows, unit_seconds=unit_s, load_end=os.getloadavg())
    print(f"load at the end {os.getloadavg()}; wrote {write_results('bench_fit_large.json', results)}")


def unreachable_case(name):
    """(source, target vertices, clean-to-target distance or None) of one unreachable case."""
    if name.startswith("spot"):
        source = unit_radius(shared_mesh("crane_spot.obj"))
        x, y, z = np.asarray(source.vertices).T
        rho = 2.0 * (np.sin(2 * x) * np.cos(3 * y) + 0.5 * z)
        if name == "spot_crane":
            target = qsa.spin_transform(source, rho, generalized=False, normalize="none").vertices
            return source, np.asarray(target), None
        clean = np.asarray(qsa.spin_transform(source, rho).vertices)
        sigma = float(name.split("_")[-1])
        noisy = clean + sigma * np.random.default_rng(0).standard_normal(clean.shape)
        w = qsa.geometry.vertex_areas(source.with_vertices(noisy))
        return source, noisy, float(qsa.geometry.shape_distance(clean, noisy, w))
    if name == "wolf":
        source = unit_radius(shared_mesh("tosca_wolf0.off"))
        return source, np.asarray(unit_radius(shared_mesh("tosca_wolf1.off")).vertices), None
    source = unit_radius(shared_mesh("crane_blub.obj"))
    x, y, z = np.asarray(source.vertices).T
    rho = 2.0 * np.sin(2 * x) * np.cos(2 * z) + y
    # model mismatch: Crane's eigenproblem, ρ per face, used as given
    rho_f = rho[np.asarray(source.faces)].mean(1)
    target = qsa.spin_transform(source, rho_f, rho_on="face", generalized=False, normalize="none")
    return source, np.asarray(target.vertices), None


def adam_loop(value_and_grad, rho, budget_s, lr):
    """optax Adam for ``budget_s`` seconds: ``(best (value, ρ, ‖∇‖), ‖∇‖ at the start, steps,
    start time)``."""
    value, grad = value_and_grad(rho)
    g0 = float(jnp.linalg.norm(grad))
    opt = optax.adam(lr)
    state, steps, start = opt.init(rho), 0, time.perf_counter()
    best = (float(value), rho, g0)
    while time.perf_counter() - start < budget_s:
        updates, state = opt.update(grad, state)
        rho = optax.apply_updates(rho, updates)
        value, grad = value_and_grad(rho)
        steps += 1
        if float(value) < best[0]:
            best = (float(value), rho, float(jnp.linalg.norm(grad)))
    return best, g0, steps, start


def adam_stationary(source, target, budget_s, lr=0.02):
    """optax Adam on the fit's objective with a time budget; gradient ratio by the library's."""
    from qsa_jax.fit import _best_start, _Pairs, _start_candidates, _TrueObjective

    w = qsa.geometry.vertex_areas(source.with_vertices(target))
    y = jnp.asarray(target)
    pairs = _Pairs(jnp.arange(source.n_vertices), y, w / jnp.sum(w),
                   qsa.geometry.rms_radius(y, w))
    objective = _TrueObjective(source, pairs, None, {})
    # the library's default start (init="auto"), chosen by the distance √(2 loss) as there
    _, rho = _best_start(_start_candidates(source, source.with_vertices(target)),
                         lambda r: float(np.sqrt(2 * objective.value_and_gradient(r)[0])))
    best, g0, steps, start = adam_loop(objective.value_and_gradient, rho, budget_s, lr)
    return dict(solver="adam (baseline)", steps=steps, seconds=time.perf_counter() - start,
                distance=float(np.sqrt(2 * best[0])), gradient_ratio=best[2] / g0,
                stationary=best[2] / g0 <= 1e-4)


UNREACHABLE_ROWS = {
    "newton_cg": ("library (newton+newton_cg)", dict(solver="newton_cg")),
    "newton_cg_alone": ("newton_cg alone (newton=False)", dict(solver="newton_cg", newton=False)),
    "sparse_gauss_newton": ("newton+sparse_gauss_newton", dict(solver="sparse_gauss_newton")),
    "levenberg_marquardt": ("newton+levenberg_marquardt", dict(solver="levenberg_marquardt")),
}


def warm_up(source, target):
    """Compile what every solver shares (spin transform, its gradient, Newton's Jacobians, the
    reduced solver's products) on this mesh, so that the rows time the solvers, not jit."""
    start = time.perf_counter()
    qsa.fit_curvature_potential(source, target, solver="newton_cg", newton=False, max_steps=1)
    _joint_newton(source, target, np.zeros(source.n_vertices), max_steps=1)
    return time.perf_counter() - start


@contextlib.contextmanager
def unshifted_trials():
    """The reduced solver as before its shifted trials (default-shift trial eigensolves, K
    factored anew every step): ``reduced_gauss_newton(shifted_trials=False)``."""
    import qsa_jax._fit_newton_cg as module

    original = module.reduced_gauss_newton
    module.reduced_gauss_newton = functools.partial(original, shifted_trials=False)
    try:
        yield
    finally:
        module.reduced_gauss_newton = original


def run_unreachable(cases, budget, max_steps, solvers, compare_shift=False,
                    out="bench_fit_unreachable.json"):
    results = {**machine(), "budget_s": budget, "cases": {}}
    print(f"machine {machine()}")
    for name in cases:
        source, target, clean = unreachable_case(name)
        print(f"\n{name}: V={source.n_vertices}" + (f", clean-to-noisy distance {clean:.3e}"
                                                    if clean else ""), flush=True)
        compile_s = warm_up(source, target)
        print(f"warm-up (compilation, one reduced step, one Newton step): {compile_s:.1f} s")
        rows = []
        runs = [(key, False) for key in solvers]
        if compare_shift:  # each newton_cg row also without the shifted trials, right after it
            runs = [r for key in solvers for r in (
                [(key, False), (key, True)] if key.startswith("newton_cg") else [(key, False)])]
        for key, unshifted in runs:
            label, options = UNREACHABLE_ROWS[key]
            label += ", unshifted trials" if unshifted else ""
            qsa.linalg.reset_counters()
            start = time.perf_counter()
            with unshifted_trials() if unshifted else contextlib.nullcontext():
                fit = qsa.fit_curvature_potential(source, target, max_steps=max_steps, **options)
            counts = qsa.linalg.counters()
            rows.append(dict(solver=label, steps=fit.steps, seconds=time.perf_counter() - start,
                             distance=fit.distance, gradient_ratio=fit.gradient_ratio,
                             stationary=fit.stationary, start=fit.start,
                             load=os.getloadavg()[0],
                             factorizations=counts["factorizations"], solves=counts["solves"],
                             shift_fallbacks=counts["shift_fallbacks"]))
            print(f"  {label}: {rows[-1]['seconds']:.1f} s, {counts['factorizations']} "
                  f"factorisations, {counts['solves']} solves, {counts['shift_fallbacks']} "
                  f"shift fallbacks, start {fit.start} (load {rows[-1]['load']:.1f})", flush=True)
        if budget > 0:
            rows.append(adam_stationary(source, target, budget))
        load = os.getloadavg()[0]
        base = rows[0]["seconds"]
        print(f"{'solver':38s} {'steps':>5s} {'seconds':>8s} {'/first':>7s} {'distance':>10s} "
              f"{'grad ratio':>10s} stationary  (load {load:.1f})")
        for r in rows:
            print(f"{r['solver']:38s} {r['steps']:5d} {r['seconds']:8.1f} {r['seconds'] / base:7.2f} "
                  f"{r['distance']:10.3e} {r['gradient_ratio']:10.2e} {r['stationary']}", flush=True)
        results["cases"][name] = dict(V=source.n_vertices, clean_distance=clean, load=load,
                                      compile_s=compile_s, rows=rows)
        print(f"wrote {write_results(out, results)}")


def other_faces_case(name):
    """(source, target, true shape or None) of a correspondence-free case (unit radius)."""
    import gpytoolbox

    if name == "ico_blub":
        import trimesh

        sphere = trimesh.creation.icosphere(5)
        return (qsa.Mesh(sphere.vertices, sphere.faces),
                unit_radius(shared_mesh("crane_blub.obj")), None)
    source, crane, _ = unreachable_case("spot_crane")
    true = source.with_vertices(crane)
    if name == "spot_remesh":
        faces = np.asarray(source.faces)
        edge = float(np.mean(np.linalg.norm(crane[faces] - crane[np.roll(faces, 1, 1)], axis=2)))
        v, f = gpytoolbox.remesh_botsch(np.array(crane), faces.astype(np.int32), 10, edge, True)
        return source, qsa.Mesh(v, f), true
    # spot_cloud: 20k area-weighted samples of the Crane-made target, fixed seed
    return source, sample_surface(true, 20000, seed=0), true


def sample_surface(mesh, n, seed):
    """``n`` points on a mesh, faces drawn by area, uniform in each face."""
    rng = np.random.default_rng(seed)
    corners = np.asarray(mesh.vertices)[np.asarray(mesh.faces)]
    area = np.asarray(qsa.geometry.face_areas(mesh))
    face = rng.choice(len(area), size=n, p=area / area.sum())
    u, v = rng.random(n), rng.random(n)
    flip = u + v > 1
    u, v = np.where(flip, 1 - u, u), np.where(flip, 1 - v, v)
    c = corners[face]
    return c[:, 0] + u[:, None] * (c[:, 1] - c[:, 0]) + v[:, None] * (c[:, 2] - c[:, 0])


def surface_distances(fitted, target, true):
    """Independent measures (trimesh proximity), relative to the target's RMS radius."""
    import trimesh

    points = np.asarray(target.vertices if isinstance(target, qsa.Mesh) else target)
    radius = float(qsa.geometry.rms_radius(points, np.ones(len(points))))
    fit_tm = trimesh.Trimesh(np.asarray(fitted.vertices), np.asarray(fitted.faces), process=False)
    d_t = trimesh.proximity.closest_point(fit_tm, points)[1] / radius
    out = dict(target_to_fit_mean=float(d_t.mean()), target_to_fit_max=float(d_t.max()))
    if isinstance(target, qsa.Mesh):
        tgt = trimesh.Trimesh(points, np.asarray(target.faces), process=False)
        d_f = trimesh.proximity.closest_point(tgt, np.asarray(fitted.vertices))[1] / radius
        out.update(fit_to_target_mean=float(d_f.mean()), fit_to_target_max=float(d_f.max()))
        if true is not None:
            d_true = trimesh.proximity.closest_point(tgt, np.asarray(true.vertices))[1] / radius
            out.update(true_to_target_mean=float(d_true.mean()),
                       true_to_target_max=float(d_true.max()))
    return out


def adam_chamfer(source, target, budget_s, lr=0.01):
    """optax Adam on the library's Chamfer distance (normalised, re-assigned every step) with a
    time budget; the gradient ratio is of the same function."""
    from qsa_jax.losses import chamfer_distance

    points = jnp.asarray(np.asarray(target.vertices if isinstance(target, qsa.Mesh) else target))

    @jax.jit
    def value_and_grad(rho):
        return jax.value_and_grad(lambda r: chamfer_distance(
            qsa.spin_transform(source, r).vertices, points))(rho)

    best, g0, steps, start = adam_loop(value_and_grad, jnp.zeros(source.n_vertices), budget_s, lr)
    return dict(solver="adam (chamfer, baseline)", steps=steps,
                seconds=time.perf_counter() - start, distance=float(np.sqrt(2 * best[0])),
                gradient_ratio=best[2] / g0, stationary=best[2] / g0 <= 1e-4, rho=best[1])


def run_other_faces(cases, budget, max_steps, baseline_steps=60,
                    results_name="bench_fit_other_faces.json"):
    """Correspondence-free cases: the ICP loop against BFGS (old path) and Adam, one run."""
    results = {**machine(), "budget_s": budget, "cases": {}}
    print(f"machine {machine()}")
    for name in cases:
        source, target, true = other_faces_case(name)
        size = (f"{target.n_vertices} vertices, {target.n_faces} faces"
                if isinstance(target, qsa.Mesh) else f"{len(target)} points")
        print(f"\n{name}: source V={source.n_vertices}; target {size}", flush=True)
        rows = []
        for label, options in (("library (icp+sparse_gauss_newton)", dict(max_steps=max_steps)),
                               ("bfgs (chamfer, old path)",
                                dict(solver="bfgs", max_steps=baseline_steps))):
            start = time.perf_counter()
            fit = qsa.fit_curvature_potential(
                source, target, loss="chamfer",
                progress=lambda e: print(f"  {e}", flush=True), **options)
            seconds = time.perf_counter() - start
            rows.append(dict(solver=label, steps=fit.steps, seconds=seconds,
                             distance=fit.distance, gradient_ratio=fit.gradient_ratio,
                             stationary=fit.stationary,
                             **surface_distances(source.with_vertices(fit.vertices), target, true)))
        adam_row = adam_chamfer(source, target, min(budget, rows[0]["seconds"]))
        rho = adam_row.pop("rho")
        # Adam's best ρ placed as chamfer_distance compares it: centroid and RMS radius
        x = np.asarray(qsa.spin_transform(source, rho).vertices)
        y = np.asarray(target.vertices if isinstance(target, qsa.Mesh) else target)
        xc, yc = x - x.mean(0), y.mean(0)
        placed = yc + xc * np.sqrt(np.mean(np.sum((y - yc) ** 2, 1)) / np.mean(np.sum(xc**2, 1)))
        adam_row.update(surface_distances(source.with_vertices(placed), target, true))
        rows.append(adam_row)
        load = os.getloadavg()[0]
        print(f"{'solver':36s} {'steps':>5s} {'seconds':>8s} {'chamfer':>10s} {'grad ratio':>10s} "
              f"{'t→fit mean':>10s} {'t→fit max':>10s} {'fit→t mean':>10s} stationary (load {load:.1f})")
        for r in rows:
            print(f"{r['solver']:36s} {r['steps']:5d} {r['seconds']:8.1f} {r['distance']:10.3e} "
                  f"{r['gradient_ratio']:10.2e} {r['target_to_fit_mean']:10.2e} "
                  f"{r['target_to_fit_max']:10.2e} {r.get('fit_to_target_mean', np.nan):10.2e} "
                  f"{r['stationary']}", flush=True)
        if "true_to_target_mean" in rows[0]:
            print(f"true shape to target: mean {rows[0]['true_to_target_mean']:.2e}, "
                  f"max {rows[0]['true_to_target_max']:.2e}")
        results["cases"][name] = dict(source_V=source.n_vertices, target=size, load=load,
                                      rows=rows)
        print(f"wrote {write_results(results_name, results)}")


def main():
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--unreachable", action="store_true", help="the unreachable-target cases")
    p.add_argument("--cases", nargs="*", default=["spot_crane", "spot_noise_1e-3",
                                                   "spot_noise_1e-2", "wolf", "blub"])
    p.add_argument("--budget", type=float, default=120.0, help="Adam's seconds per case")
    p.add_argument("--max-steps", type=int, default=50, help="step limit of the library and LM")
    p.add_argument("--solvers", nargs="*", default=list(UNREACHABLE_ROWS),
                   choices=list(UNREACHABLE_ROWS), help="rows of --unreachable (Adam: --budget)")
    p.add_argument("--compare-shift", action="store_true",
                   help="--unreachable: each newton_cg row also with unshifted trial eigensolves")
    p.add_argument("--quick", action="store_true", help="wolf0 only, fewer steps")
    p.add_argument("--tol", type=float, default=1e-6)
    p.add_argument("--meshes", nargs="*", default=["tosca_wolf0.off", "crane_blub.obj"])
    p.add_argument("--adam-budget", type=float, default=120.0, help="seconds for the baseline")
    p.add_argument("--other-faces", action="store_true",
                   help="correspondence-free cases (spot_remesh, spot_cloud, ico_blub)")
    p.add_argument("--baseline-steps", type=int, default=60, help="BFGS steps (--other-faces)")
    p.add_argument("--results",
                   help="JSON file name in benchmarks/results/ (--other-faces, --unreachable)")
    p.add_argument("--large", action="store_true",
                   help="the 13.9k-vertex round trip (subdivided bunny), first call included")
    args = p.parse_args()
    if args.large:
        return large_round_trip()
    if args.other_faces:
        cases = [c for c in args.cases if c in OTHER_FACES] or list(OTHER_FACES)
        return run_other_faces(cases, args.budget, args.max_steps, args.baseline_steps,
                               args.results or "bench_fit_other_faces.json")
    if args.unreachable:
        return run_unreachable(args.cases, args.budget, args.max_steps, args.solvers,
                               args.compare_shift, args.results or "bench_fit_unreachable.json")
    meshes = args.meshes[:1] if args.quick else args.meshes
    scale = 0.5 if args.quick else 1.0
    results = {**machine(), "tol": args.tol, "meshes": {}}
    print(f"machine {machine()}; tolerance: relative shape distance ≤ {args.tol:g}")
    for name in meshes:
        if not (DATA / name).exists():
            print(f"skip {name}: not found in {DATA}")
            continue
        source, target = problem(name)
        print(f"\n{name}: V={source.n_vertices}, F={source.n_faces}")
        # warm the compilation caches so that every solver is timed without jit compile
        qsa.spin_transform(source, np.zeros(source.n_vertices)).vertices.block_until_ready()
        _joint_newton(source, target.vertices, np.zeros(source.n_vertices), max_steps=1)
        rows = [adam(source, target, args.tol, args.adam_budget * scale, lr=0.05)]
        for solver, steps in STEPS.items():
            rows.append(run_solver(source, target, solver, args.tol, max(2, int(steps * scale))))
        base = rows[0]["milestones"]
        keys = [f"{m:.0e}" for m in MILESTONES]
        print(f"{'solver':20s} {'steps':>5s} {'evals':>5s} {'seconds':>8s} {'distance':>9s} | "
              + " ".join(f"{'t(' + k + ')':>9s}" for k in keys) + " | time/adam per milestone")
        for r in rows:
            ms = r["milestones"]
            r["ratio_to_adam"] = {k: (ms[k] / base[k] if ms[k] is not None and base[k] else None)
                                  for k in keys}
            fmt = lambda v, f: "—" if v is None else format(v, f)  # noqa: E731
            print(f"{r['solver']:20s} {r['steps']:5d} {r['evaluations']:5d} {r['seconds']:8.1f} "
                  f"{r['distance']:9.2e} | " + " ".join(f"{fmt(ms[k], '.1f'):>9s}" for k in keys)
                  + " | " + " ".join(fmt(r["ratio_to_adam"][k], ".2f") for k in keys))
        results["meshes"][name] = dict(V=source.n_vertices, F=source.n_faces, rows=rows)
    print(f"\nwrote {write_results('bench_fit.json', results)}")


if __name__ == "__main__":
    main()
