"""Benchmark of the as-isometric-as-possible spin transformation (qsa_jax.aiap, thesis Ch. 7).

Everything in ONE run, with the plain spin transformation (one solve, compiled, new ρ) as the
time unit measured in the same run (the machine is shared: ratios, not seconds, compare):

1. wolf0 → wolf1 (TOSCA, unit radius, ρ = half-density difference, Eq. 3.6), w = 10:
   formulation "potential" with ``solver="newton_cg"`` (reduced Gauss–Newton, the default),
   ``"lbfgs"`` (the old default) and ``"newton"`` (joint Gauss–Newton); steps, time / plain
   spin, edge and area distortion (qsa_jax.aiap.isometric_distortion) and RMS distance to the
   true pose (fit.shape_distance). Each solver is run once before timing (compilation); its
   time is the wall time of the whole call (results and metrics included), with the
   factorisations and solved columns it did (qsa_jax.linalg.counters: a load-independent
   measure of the work); the default solver's time is the median of 5 runs. The plain spin is
   the median of 3 solves (compiled, each with a new
   ρ and ``warm_start=False``, i.e. without the eigensolver's memory of an earlier call). Each
   of the default solver's 5 runs is also followed by such a plain spin, and the median of the
   5 pairs' ratios is printed (``times_plain_spin_paired``): each pair sees one machine speed.
   Seconds on this shared machine drift by up to 2× within minutes, so every row also gives
   ``LA×``: its factorisations and solves priced by a factorisation and a back-substitution
   of the same mesh's E timed in the same run (medians of 7), over the plain spin's.
2. The trade-off over 5 weights, warm-started along w (aiap_tradeoff, default solver),
   against cold solves at each of its weights, 5 times (pairs: sweep, then the cold solves,
   each pair with its own ρ perturbation): wall and linear-algebra ratios to the cold solve at
   w = 10 and to the mean cold solve, and each weight's objective over its cold solve's.
3. Pose paths ρ(t) = tρ (aiap_path, 4 frames) on the chain wolf0 → wolf1 → wolf2, and
   (3 frames) on the TOSCA cat pair (27.9k vertices, 2 holes: natural boundary conditions),
   against linear vertex interpolation: edge distortion along the path, distance to the pose
   at t = 1.
4. Armadillo (43k vertices, ρ = 3 sin(2πx) cos(2πy), unit radius; no true pose): the default
   solver to convergence, the old ones capped (``--armadillo-steps``), time / plain spin and
   distortion. ``--quick`` skips it.

Writes benchmarks/results/bench_aiap.json. Run:  python benchmarks/bench_aiap.py [--quick]
Needs ../shared/data; without it the script says so and exits 0.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import time
from pathlib import Path

import jax
import numpy as np

import qsa_jax
from qsa_jax import Mesh, linalg, load_mesh, spin_transform
from qsa_jax.aiap import aiap_path, aiap_spin_transform, aiap_tradeoff, isometric_distortion
from qsa_jax.fit import half_density_potential, shape_distance
from qsa_jax._patterns import vertex_pattern
from qsa_jax.dirac import spin_matrix_blocks
from qsa_jax.geometry import vertex_areas
from qsa_jax.linalg._cache import EIGEN
from qsa_jax.linalg._eigen import shifted_factor

ROOT = Path(__file__).resolve().parents[1]
DATA = ROOT.parent / "shared" / "data"
RESULTS = ROOT / "benchmarks" / "results"
REPEATS = 3  # plain spins whose median is the unit
PAIRS = 5  # runs of the default solver, each followed by a plain spin (paired ratios)


def unit_radius(mesh: Mesh) -> Mesh:
    v = np.asarray(mesh.vertices)
    v = v - v.mean(0)
    return Mesh(v / np.linalg.norm(v, axis=1).max(), mesh.topology)


def counted(fn):
    """``(fn(), wall seconds, factorisations, solved columns)``: the linear algebra it did."""
    linalg.reset_counters()
    start = time.perf_counter()
    out = fn()
    seconds = time.perf_counter() - start
    c = linalg.counters()
    counted.eigen_cache_hits = c["eigen_cache_hits"]  # eigensolves answered from an earlier call
    counted.warm_starts = c["warm_starts"]  # eigensolves started from an earlier call's vector
    return out, seconds, c["factorizations"], c["solve_columns"]


def plain_seconds(mesh, rho, repeats=REPEATS):
    """The unit: one plain spin transformation (compiled, a new ρ, no warm start from an
    earlier call), median of ``repeats``; with its factorisations and solved columns."""
    jax.block_until_ready(spin_transform(mesh, rho, warm_start=False).vertices)  # compile
    runs = [counted(lambda k=k: jax.block_until_ready(
        spin_transform(mesh, np.asarray(rho) * (1 + 1e-6 * (k + 1)), warm_start=False)))
        for k in range(repeats)]
    out = runs[0][0]
    plain_seconds.linalg = {"factorizations": runs[0][2], "solve_columns": runs[0][3]}
    plain_seconds.unit = unit_costs(mesh, rho)
    return out, float(np.median([r[1] for r in runs]))


def unit_costs(mesh, rho, repeats=7):
    """Seconds of one numeric factorisation of ``E(ρ) + τM_V`` (a new τ each time, so never a
    cache hit) and of one back-substitution with it, medians of ``repeats``: the prices that
    turn a run's counts into a load-robust "linear algebra × plain spin"."""
    values = np.asarray(spin_matrix_blocks(mesh, jax.numpy.asarray(rho)))
    pattern, mass = vertex_pattern(mesh.topology), np.asarray(vertex_areas(mesh))
    b = np.random.default_rng(0).standard_normal(2 * mesh.n_vertices) * (1 + 1j)
    factor, solve = [], []
    for k in range(repeats):
        t = time.perf_counter()
        get = shifted_factor(pattern, values, mass, 1e-9 * (k + 1))
        factor.append(time.perf_counter() - t)
        t = time.perf_counter()
        get().solve(b)
        solve.append(time.perf_counter() - t)
    return {"factorization_seconds": float(np.median(factor)),
            "solve_seconds": float(np.median(solve))}


def work_ratio(factorizations, columns):
    """The run's linear algebra priced by :func:`unit_costs`, over the plain spin's."""
    u, p = plain_seconds.unit, plain_seconds.linalg
    cost = lambda f, c: f * u["factorization_seconds"] + c * u["solve_seconds"]  # noqa: E731
    return cost(factorizations, columns) / cost(p["factorizations"], p["solve_columns"])


def distance(x, target):
    if target is None:
        return float("nan")
    return float(shape_distance(x, target.vertices, vertex_areas(target)))


def row(name, source, x, target, t_plain, **extra):
    d = isometric_distortion(source, x)
    out = dict(solver=name, edge_mean=d["edge_mean"], area_mean=d["area_mean"],
               rms_to_pose=distance(x, target))
    if "seconds" in extra:
        extra["times_plain_spin"] = extra["seconds"] / t_plain
    if "factorizations" in extra:
        extra["linear_algebra_times_plain_spin"] = work_ratio(extra["factorizations"],
                                                              extra["solve_columns"])
    out.update(extra)
    return out


def solvers(source, rho, target, t_plain, max_steps=None, weight=10.0):
    """Every "potential" solver; ``max_steps`` caps the old ones (not the default)."""
    rows = []
    for solver in ("newton_cg", "lbfgs", "newton"):
        # compile, at other values: with ρ itself, the first counted run would be answered its
        # first eigensolves from this call's cache (8 factorisations and 111 solves on the wolf
        # instead of 11 and 126, as the 2026-12-18 runs before this fix reported)
        # newton_cg runs its whole solve, so that no later step's path is compiled in the first
        # counted run (with max_steps=1 it was: that run's pair was 16× against 9× for the rest)
        aiap_spin_transform(source, np.asarray(rho) * (1 - 1e-7), weight=weight, solver=solver,
                            max_steps=None if solver == "newton_cg" else 1)
        cap = {} if max_steps is None or solver == "newton_cg" else {"max_steps": max_steps}
        # the default solver: median wall time of PAIRS runs, each with ρ scaled by 1 + 1e-9 k
        # so that no eigensolve is answered from the cache of the run before, and each followed
        # by a plain spin: a pair's ratio is measured at one machine speed (it drifts within a
        # run), and their median is the drift-robust wall ratio; the slow old solvers once
        # Each run starts without the eigensolver's memory of earlier calls, as the plain spin
        # (warm_start=False) does: else runs 2–5 warm-start their first eigensolve from the plain
        # spin just before them (nearly the same ρ: its eigenvector, and its factor as the
        # preconditioner), one factorisation and 4–8 solves fewer than a cold solve (9 / 111–115
        # against 10 / 119 on the wolf), which the runs of 2026-12-18 before 18:10 did.
        runs, pairs, hits, warm = [], [], [], []
        for k in range(PAIRS if solver == "newton_cg" else 1):
            EIGEN.clear()
            runs.append(counted(lambda k=k: aiap_spin_transform(
                source, np.asarray(rho) * (1 + 1e-9 * k), weight=weight, solver=solver, **cap)))
            hits.append(counted.eigen_cache_hits)
            warm.append(counted.warm_starts)
            if solver == "newton_cg":
                _, unit, _, _ = counted(lambda k=k: jax.block_until_ready(spin_transform(
                    source, np.asarray(rho) * (1 + 1e-6 * (k + 7)), warm_start=False).vertices))
                pairs.append(runs[-1][1] / unit)
        res, _, factorizations, columns = runs[0]
        wall = float(np.median([r[1] for r in runs]))
        extra = {"times_plain_spin_paired": float(np.median(pairs)),
                 "paired_ratios": pairs} if pairs else {}
        rows.append(row(solver, source, res.vertices, target, t_plain, steps=res.steps,
                        evaluations=res.evaluations, seconds=wall, solver_seconds=res.seconds,
                        reason=res.reason, objective=res.objective,
                        rho_misfit=res.metrics["rho_misfit"], factorizations=factorizations,
                        solve_columns=columns, eigen_cache_hits=hits, warm_starts=warm, **extra))
    return rows


def show(title, rows):
    print(f"\n{title}")
    print(f"{'solver':22s} {'steps':>5s} {'s':>7s} {'×plain':>7s} {'LA×':>6s} {'edge':>7s} {'area':>7s} "
          f"{'rms→pose':>8s} {'objective':>10s} {'factor.':>7s} {'solves':>6s}")
    for r in rows:
        if "paired_ratios" in r:
            print(f"{r['solver']}: wall / the plain spin run right after it, {len(r['paired_ratios'])}"
                  f" pairs: {np.round(r['paired_ratios'], 2).tolist()}, median "
                  f"{r['times_plain_spin_paired']:.2f}×")
    for r in rows:
        print(f"{r['solver']:22s} {r.get('steps', ''):>5} {r.get('seconds', float('nan')):7.2f} "
              f"{r.get('times_plain_spin', float('nan')):7.1f} "
              f"{r.get('linear_algebra_times_plain_spin', float('nan')):6.1f} {r['edge_mean']:7.4f} "
              f"{r['area_mean']:7.4f} {r['rms_to_pose']:8.4f} "
              f"{r.get('objective', float('nan')):10.3e} {r.get('factorizations', ''):>7} "
              f"{r.get('solve_columns', ''):>6}")


def save(report):
    """Write the report so far (atomically): a long run that is cut off keeps its sections."""
    out = RESULTS / "bench_aiap.json"
    tmp = out.with_suffix(".json.tmp")
    tmp.write_text(json.dumps(report, indent=1, default=float))
    os.replace(tmp, out)
    return out


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--quick", action="store_true", help="skip the armadillo")
    ap.add_argument("--armadillo-steps", type=int, default=2)
    ap.add_argument("--resume", action="store_true",
                    help="keep the solver and trade-off sections of the existing JSON and run "
                         "the pose paths and the armadillo (their own plain-spin baselines)")
    args = ap.parse_args(argv)
    if not DATA.is_dir():
        print(f"skipped: {DATA} does not exist (the TOSCA meshes are needed)")
        return 0
    RESULTS.mkdir(parents=True, exist_ok=True)
    start = time.perf_counter()
    report = {"machine": platform.platform(), "python": sys.version.split()[0],
              "jax": jax.__version__, "qsa_jax": qsa_jax.__version__,
              "backend": jax.default_backend(), "load_average_start": os.getloadavg(),
              "normalisation": "unit radius (max |v − mean| = 1)", "weight": 10.0}
    wolf = [unit_radius(load_mesh(DATA / f"tosca_wolf{k}.off")) for k in range(3)]
    rho = half_density_potential(wolf[0], wolf[1])
    plain, t_plain = plain_seconds(wolf[0], rho)
    if args.resume:
        old = json.loads((RESULTS / "bench_aiap.json").read_text())
        report.update({k: old[k] for k in ("wolf0->wolf1", "tradeoff", "load_average_start")})
        report["resumed"] = {"load_average": os.getloadavg(), "plain_spin_seconds": t_plain}
    else:
        solver_section(report, wolf, rho, plain, t_plain)
        tradeoff_section(report, wolf, rho, t_plain)
    paths_section(report, wolf)
    if not args.quick:
        armadillo_section(report, args.armadillo_steps)
    report["load_average_end"] = os.getloadavg()
    print(f"load average at the start {report['load_average_start']}, at the end "
          f"{report['load_average_end']}")
    report["total_seconds"] = time.perf_counter() - start
    out = save(report)
    print(f"\nload average {os.getloadavg()}; wrote {out} ({report['total_seconds']:.0f}s)")
    return 0


def solver_section(report, wolf, rho, plain, t_plain):
    rows = [row("source (identity)", wolf[0], wolf[0].vertices, wolf[1], t_plain),
            row("plain spin", wolf[0], plain.vertices, wolf[1], t_plain, seconds=t_plain,
                **plain_seconds.linalg)]
    rows += solvers(wolf[0], rho, wolf[1], t_plain)
    rows.append(row("true pose", wolf[0], wolf[1].vertices, wolf[1], t_plain))
    report["wolf0->wolf1"] = {"V": wolf[0].n_vertices, "plain_spin_seconds": t_plain,
                              "rows": rows}
    show(f"wolf0 → wolf1 (V={wolf[0].n_vertices}), plain spin {t_plain:.3f}s", rows)
    save(report)


def tradeoff_section(report, wolf, rho, t_plain, pairs=5):
    """The sweep over 5 weights against cold solves in the same run: ``pairs`` times, with ρ
    perturbed by 1e-9·k (no cached eigensolve), the sweep and then a cold solve at each of its
    weights. Ratios per pair (one machine speed each), and their medians: against the cold
    solve at w = 10 (the default) and against the mean cold solve of the five weights."""
    weights = [3.0, 5.0, 10.0, 20.0, 30.0]
    runs, hits = [], []
    for k in range(pairs):
        r = np.asarray(rho) * (1 + 1e-9 * (k + 11))
        sweep = counted(lambda: aiap_tradeoff(wolf[0], r, weights, target=wolf[1]))
        hits.append(counted.eigen_cache_hits)
        cold = []
        for w in weights:
            cold.append(counted(lambda w=w: aiap_spin_transform(wolf[0], r, weight=w)))
            hits.append(counted.eigen_cache_hits)
        runs.append((sweep, cold))
    curve, total, factorizations, columns = runs[0][0]
    cold = runs[0][1]
    at10 = weights.index(10.0)
    by_pair = [s[1] / c[at10][1] for s, c in runs]
    by_mean = [s[1] / np.mean([x[1] for x in c]) for s, c in runs]
    la = work_ratio(factorizations, columns) / work_ratio(cold[at10][2], cold[at10][3])
    la_mean = work_ratio(factorizations, columns) / np.mean([work_ratio(x[2], x[3]) for x in cold])
    cold_objective = np.array([x[0].objective for x in cold])
    cold_distance = np.array([distance(x[0].vertices, wolf[1]) for x in cold])
    report["tradeoff"] = {
        **curve.to_dict(), "total_seconds": total, "factorizations": factorizations,
        "solve_columns": columns, "pairs": pairs, "eigen_cache_hits": hits,
        "times_cold_w10_per_pair": by_pair, "times_cold_w10": float(np.median(by_pair)),
        "times_mean_cold_per_pair": by_mean, "times_mean_cold": float(np.median(by_mean)),
        "linear_algebra_times_cold_w10": la, "linear_algebra_times_mean_cold": la_mean,
        "cold_seconds": [x[1] for x in cold], "cold_steps": [x[0].steps for x in cold],
        "cold_factorizations": [x[2] for x in cold], "cold_solve_columns": [x[3] for x in cold],
        "cold_objective": cold_objective.tolist(), "cold_rms_to_pose": cold_distance.tolist(),
        "objective_over_cold": (np.array([x.objective for x in curve.results])
                                / cold_objective).tolist(),
        "times_plain_spin": total / t_plain}
    print(f"\ntrade-off over w = {weights} (default solver, warm-started), {pairs} pairs with "
          f"cold solves at each weight: sweep {total:.1f}s; × the cold solve at w = 10 "
          f"{np.round(by_pair, 2).tolist()} (median {np.median(by_pair):.2f}×; linear algebra "
          f"{la:.2f}×); × the mean cold solve {np.round(by_mean, 2).tolist()} (median "
          f"{np.median(by_mean):.2f}×; linear algebra {la_mean:.2f}×)")
    print(f"  steps {curve.steps.tolist()} (cold {[x[0].steps for x in cold]}); factorisations "
          f"{factorizations}, solves {columns} (cold w = 10: {cold[at10][2]}, {cold[at10][3]})")
    print(f"  objective / cold {np.round(report['tradeoff']['objective_over_cold'], 5).tolist()}; "
          f"edge {np.round(curve.edge_distortion, 4).tolist()}; rms→pose "
          f"{np.round(curve.target_distance, 4).tolist()} (cold {np.round(cold_distance, 4).tolist()})")
    save(report)


def paths_section(report, wolf):
    report["paths"] = {}
    ts = np.linspace(0.0, 1.0, 4)
    for a, b in ((0, 1), (1, 2)):
        r_ab = half_density_potential(wolf[a], wolf[b])
        path, wall, _, _ = counted(lambda: aiap_path(wolf[a], r_ab, ts, target=wolf[b],
                                                     weight=10.0))
        key = f"wolf{a}->wolf{b}"
        report["paths"][key] = {**path.to_dict(), "total_seconds": wall}
        print(f"\npath {key}: edge distortion along t {np.round(path.edge_distortion, 4).tolist()}"
              f" (linear interpolation {np.round(path.linear_edge_distortion, 4).tolist()}); "
              f"RMS to the pose at t=1 {path.target_distance:.4f}; steps "
              f"{path.steps.tolist()}, {wall:.1f}s")
    cats = [unit_radius(load_mesh(DATA / f"tosca_cat{k}.off")) for k in range(2)]
    r_cat = half_density_potential(cats[0], cats[1])
    path, wall, _, _ = counted(lambda: aiap_path(cats[0], r_cat, np.linspace(0.0, 1.0, 3),
                                                 target=cats[1], weight=10.0))
    report["paths"]["cat0->cat1"] = {**path.to_dict(), "total_seconds": wall,
                                     "V": cats[0].n_vertices,
                                     "boundary_loops": len(cats[0].topology.boundary_loops)}
    print(f"\npath cat0->cat1 (V={cats[0].n_vertices}, "
          f"{len(cats[0].topology.boundary_loops)} holes): edge distortion along t "
          f"{np.round(path.edge_distortion, 4).tolist()} (linear interpolation "
          f"{np.round(path.linear_edge_distortion, 4).tolist()}); RMS to the pose at t=1 "
          f"{path.target_distance:.4f}; steps {path.steps.tolist()}, {wall:.1f}s")

    save(report)


def armadillo_section(report, max_steps):
    arm = unit_radius(load_mesh(DATA / "stanford_armadillo.obj"))
    x, y, _ = np.asarray(arm.vertices).T
    rho_a = 3.0 * np.sin(2 * np.pi * x) * np.cos(2 * np.pi * y)
    plain_a, t_a = plain_seconds(arm, rho_a)
    rows_a = [row("plain spin", arm, plain_a.vertices, None, t_a, seconds=t_a,
                  **plain_seconds.linalg)]
    rows_a += solvers(arm, rho_a, None, t_a, max_steps=max_steps)
    report["armadillo"] = {"V": arm.n_vertices, "rho": "3 sin(2πx) cos(2πy), unit radius",
                           "max_steps": max_steps, "plain_spin_seconds": t_a,
                           "rows": rows_a}
    show(f"armadillo (V={arm.n_vertices}), plain spin {t_a:.3f}s, max_steps {max_steps}",
         rows_a)
    save(report)


if __name__ == "__main__":
    sys.exit(main())
