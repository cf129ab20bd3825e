"""Benchmark and evaluation of the as-isometric-as-possible spin transformation (thesis Ch. 7).

Writes
  benchmarks/results/bench_aiap.json      evaluation table, timings, hermitian-relaxation findings
  benchmarks/results/aiap_tradeoff.json   the trade-off curves (per weight) on wolf0 → wolf1
  benchmarks/results/aiap_tradeoff.png    the trade-off figure

1. Evaluation (TOSCA wolf0 → wolf1, wolf0 → wolf2, all scaled to unit radius; ρ = the
   half-density difference, Eq. 3.6): the source itself, the plain spin transformation, the
   naive baseline of Sec. 7.1, AIAP "potential" (w = 10) and AIAP "sphere" (w = 1), and the true
   pose, on edge / area / angle distortion (qsa_jax.isometric.isometric_distortion) and the RMS
   distance to the true pose (qsa_jax.fit.shape_distance). ``--fit`` adds the guide
   ρ = fit_curvature_potential(wolf0, pose, solver="bfgs") (slow: minutes per pose).
2. The trade-off over w for both methods (Sec. 7.4, step 4).
3. Timing to tolerance on wolf (4,344 V) and blub (7,106 V, synthetic ρ): both methods against
   baselines measured in the same run — the plain spin transformation (one solve), and for
   "sphere" an unpreconditioned first-order Riemannian gradient descent on the same objective.
4. The Hermitian relaxation (7.5) on a 162-vertex sphere (both structures).

Run:  python benchmarks/bench_aiap.py [--quick] [--fit] [--fit-steps N]
``--quick`` skips wolf2, blub and the relaxation (about a third of the time). Needs
../shared/data; without it the script says so and exits 0.
"""

from __future__ import annotations

import argparse
import json
import platform
import sys
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

import qsa_jax
from qsa_jax import Mesh, load_mesh, spin_transform
from qsa_jax.fit import fit_curvature_potential, half_density_potential, shape_distance
from qsa_jax.geometry import vertex_areas
from qsa_jax.isometric import (
    _evaluate,
    _retract,
    aiap_spin_transform,
    aiap_tradeoff,
    hermitian_relaxation,
    isometric_distortion,
    naive_isometric_transform,
    plot_tradeoff,
)
from qsa_jax.spin import normalize_rho

ROOT = Path(__file__).resolve().parents[1]
DATA = ROOT.parent / "shared" / "data"
RESULTS = ROOT / "benchmarks" / "results"


def unit_radius(mesh: Mesh) -> Mesh:
    v = np.asarray(mesh.vertices)
    v = v - v.mean(0)
    return Mesh(v / np.linalg.norm(v, axis=1).max(), mesh.topology)


def row(name, source, x, target=None, **extra):
    d = isometric_distortion(source, x)
    out = dict(method=name, edge_mean=d["edge_mean"], edge_max=d["edge_max"],
               area_mean=d["area_mean"], angle_mean_deg=d["angle_mean_deg"])
    if target is not None:
        out["rms_to_pose"] = float(shape_distance(x, target.vertices, vertex_areas(target)))
    out.update(extra)
    return out


def timed(f, *args, **kw):
    start = time.perf_counter()
    out = jax.block_until_ready(f(*args, **kw))
    return out, time.perf_counter() - start


def evaluate(source, target, rho, label):
    """The comparison table for one guide ρ."""
    rows = [row("source (identity)", source, source.vertices, target)]
    plain, t_plain = timed(spin_transform, source, rho)  # includes compilation on first use
    rows.append(row("plain spin", source, plain.vertices, target, seconds=t_plain))
    (nx, _, _), t_naive = timed(naive_isometric_transform, source, rho)
    rows.append(row("naive (Sec. 7.1)", source, nx, target, seconds=t_naive))
    for method, w in (("potential", 10.0), ("sphere", 1.0)):
        init = "ones" if method == "sphere" else "target"
        res = aiap_spin_transform(source, rho, weight=w, method=method, init=init)
        rows.append(row(f"AIAP {method} w={w:g}", source, res.vertices, target,
                        seconds=res.seconds, iterations=res.iterations, reason=res.reason,
                        rho_misfit=res.metrics["rho_misfit"],
                        rho_achieved_misfit=res.metrics["rho_achieved_misfit"],
                        poisson_residual=res.metrics["poisson_residual"]))
        if res.spin_vertices is not None:
            rows.append(row(f"  (exact spin by ρ′, {method})", source, res.spin_vertices, target))
    rows.append(row("true pose", source, target.vertices, target))
    print(f"\n{label}")
    print(f"{'method':34s} {'edge':>7s} {'edge max':>8s} {'area':>7s} {'angle°':>7s} "
          f"{'rms→pose':>8s} {'ρ misfit':>8s} {'its':>4s} {'s':>6s}")
    for r in rows:
        print(f"{r['method']:34s} {r['edge_mean']:7.4f} {r['edge_max']:8.4f} "
              f"{r['area_mean']:7.4f} {r['angle_mean_deg']:7.3f} {r['rms_to_pose']:8.4f} "
              f"{r.get('rho_misfit', float('nan')):8.3f} {r.get('iterations', ''):>4} "
              f"{r.get('seconds', float('nan')):6.2f}")
    return rows


def first_order_sphere(mesh, rho, weight, max_iter, target_objective):
    """Baseline: Riemannian gradient descent (no preconditioner), Armijo + step doubling."""
    rho_t = normalize_rho(mesh, jnp.asarray(rho))
    lam = jnp.tile(jnp.array([1.0, 0, 0, 0]), (mesh.n_vertices, 1))
    f, *_, g = _evaluate(mesh, lam, rho_t, weight, True)
    f, t, start = float(f), 1.0, time.perf_counter()
    reached = None
    for it in range(1, max_iter + 1):
        gg = float(jnp.sum(g * g))
        while True:
            trial = _retract(lam - t * g)
            out = _evaluate(mesh, trial, rho_t, weight, True)
            if float(out[0]) <= f - 1e-4 * t * gg or t < 1e-12:
                break
            t *= 0.5
        lam, f, g = trial, float(out[0]), out[4]
        t *= 2.0
        if reached is None and f <= target_objective:
            reached = (it, time.perf_counter() - start)
    return dict(iterations=max_iter, seconds=time.perf_counter() - start, objective=f,
                reached_aiap_objective_at=reached)


def timing(mesh, rho, label, first_order_iters):
    spin_transform(mesh, rho)  # compile; time a new ρ (no cached factor)
    _, t_plain = timed(spin_transform, mesh, np.asarray(rho) * (1 + 1e-6))
    out = {"mesh": label, "V": mesh.n_vertices, "plain_spin_seconds": t_plain}
    for method, w in (("potential", 10.0), ("sphere", 1.0)):
        init = "ones" if method == "sphere" else "target"
        aiap_spin_transform(mesh, rho, weight=w, method=method, init=init, max_iter=2)  # compile
        res = aiap_spin_transform(mesh, rho, weight=w, method=method, init=init)
        out[method] = dict(weight=w, iterations=res.iterations, evaluations=res.evaluations,
                           seconds=res.seconds, reason=res.reason, objective=res.objective,
                           seconds_per_plain_spin=res.seconds / t_plain,
                           edge_mean=res.metrics["edge_mean"])
    fo = first_order_sphere(mesh, rho, 1.0, first_order_iters, out["sphere"]["objective"] * (1 + 1e-3))
    fo["objective_gap_vs_lbfgs"] = (fo["objective"] - out["sphere"]["objective"]) / out["sphere"]["objective"]
    out["sphere_first_order_baseline"] = fo
    print(f"\n{label} (V={mesh.n_vertices}): plain spin {t_plain:.2f}s; "
          f"potential {out['potential']['iterations']} its {out['potential']['seconds']:.1f}s "
          f"({out['potential']['reason']}); sphere {out['sphere']['iterations']} its "
          f"{out['sphere']['seconds']:.1f}s ({out['sphere']['reason']}); first-order baseline "
          f"{first_order_iters} its {fo['seconds']:.1f}s, objective gap "
          f"{fo['objective_gap_vs_lbfgs']:.2e}, reached L-BFGS objective (+0.1%) at "
          f"{fo['reached_aiap_objective_at']}")
    return out


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--quick", action="store_true", help="skip wolf2, blub and the relaxation")
    ap.add_argument("--fit", action="store_true", help="also use ρ fitted to the pose (slow)")
    ap.add_argument("--fit-steps", type=int, default=200)
    args = ap.parse_args(argv)
    if not DATA.is_dir():
        print(f"skipped: {DATA} does not exist (the TOSCA meshes are needed)")
        return 0
    RESULTS.mkdir(parents=True, exist_ok=True)
    start = time.perf_counter()
    report = {"machine": platform.platform(), "python": sys.version.split()[0],
              "jax": jax.__version__, "qsa_jax": qsa_jax.__version__,
              "backend": jax.default_backend(), "normalisation": "unit radius (max |v − mean| = 1)",
              "evaluation": {}, "timing": []}
    wolf0 = unit_radius(load_mesh(DATA / "tosca_wolf0.off"))
    poses = ["tosca_wolf1.off"] + ([] if args.quick else ["tosca_wolf2.off"])
    for pose in poses:
        target = unit_radius(load_mesh(DATA / pose))
        rho = half_density_potential(wolf0, target)
        key = f"wolf0->{pose[6:11]}"
        report["evaluation"][f"{key} half-density ρ"] = evaluate(
            wolf0, target, rho, f"{key}, guide: half-density ρ (Eq. 3.6)")
        if args.fit:
            fit = fit_curvature_potential(wolf0, target, solver="bfgs", max_steps=args.fit_steps)
            print(f"fitted ρ: {fit.steps} steps, distance {fit.distance:.4f}")
            report["evaluation"][f"{key} fitted ρ"] = evaluate(
                wolf0, target, fit.rho, f"{key}, guide: fitted ρ ({fit.steps} BFGS steps, "
                f"spin distance {fit.distance:.4f})")
            report["evaluation"][f"{key} fitted ρ"].insert(0, {"fit_steps": fit.steps,
                                                               "fit_distance": fit.distance})

    # trade-off on wolf0 → wolf1
    target = unit_radius(load_mesh(DATA / "tosca_wolf1.off"))
    rho = half_density_potential(wolf0, target)
    curves = {
        "potential": aiap_tradeoff(wolf0, rho, [1.0, 3.0, 10.0, 30.0], method="potential",
                                   target=target),
        "sphere": aiap_tradeoff(wolf0, rho, [0.1, 1.0, 10.0, 100.0], method="sphere",
                                init="ones", target=target),
    }
    ev = {r["method"]: r for r in report["evaluation"]["wolf0->wolf1 half-density ρ"]}
    # the plain transformation (edge ≈ 0.8, rms ≈ 0.46) is off the scale: it is in the JSON
    refs = {name: (ev[key]["edge_mean"], ev[key]["rms_to_pose"]) for name, key in
            (("naive", "naive (Sec. 7.1)"), ("true pose", "true pose"),
             ("source", "source (identity)"))}
    refs["true pose"] = (refs["true pose"][0], None)
    refs["source"] = (None, refs["source"][1])  # its distortion is 0
    png = plot_tradeoff(curves, RESULTS / "aiap_tradeoff.png", references=refs,
                        title="AIAP trade-off, wolf0 → wolf1, half-density ρ "
                              "(plain spin: edge 0.8, rms 0.46, off the scale)")
    data = {k: c.to_dict() for k, c in curves.items()}
    data["references"] = {k: ev[v] for k, v in (("plain", "plain spin"),
                                                ("naive", "naive (Sec. 7.1)"),
                                                ("true pose", "true pose"),
                                                ("source", "source (identity)"))}
    (RESULTS / "aiap_tradeoff.json").write_text(json.dumps(data, indent=1))
    print(f"\ntrade-off → {png}")
    for k, c in curves.items():
        for i, w in enumerate(c.weights):
            print(f"  {k:9s} w={w:7g}: edge {c.edge_distortion[i]:.4f}  ρ′ misfit "
                  f"{c.rho_misfit[i]:.3f}  rms→pose {c.target_distance[i]:.4f}  "
                  f"its {c.iterations[i]:3d}  {c.seconds[i]:.1f}s")

    # timing
    report["timing"].append(timing(wolf0, rho, "wolf0 (half-density ρ to wolf1)", 100))
    if not args.quick:
        import trimesh

        blub = unit_radius(load_mesh(DATA / "crane_blub.obj"))
        x, y, z = np.asarray(blub.vertices).T
        rho_b = 4.0 * np.sin(3 * x) * np.cos(2 * y) + 2.0 * z
        report["timing"].append(timing(blub, rho_b, "blub (ρ = 4 sin 3x cos 2y + 2z)", 100))

        s = trimesh.creation.icosphere(2)
        rng = np.random.default_rng(1)
        v = s.vertices * (1 + 0.1 * rng.uniform(-1, 1, (len(s.vertices), 1)))
        sphere = Mesh(v, s.faces)
        r = 4.0 * np.sin(3 * v[:, 0]) * np.cos(2 * v[:, 1])
        report["hermitian_relaxation"] = {}
        for structure in ("quaternionic", "real"):
            rel, t_rel = timed(hermitian_relaxation, sphere, r, structure=structure)
            report["hermitian_relaxation"][structure] = {**rel.summary(), "seconds": t_rel}
            print(f"\nHermitian relaxation ({structure}, V={sphere.n_vertices}): objective "
                  f"{rel.objective:.6f}, best global scaling {rel.objective_scaling:.6f}, A = I "
                  f"{rel.objective_identity:.6f}; E·A⁻¹ ρ-valid: {rel.validity.valid} "
                  f"(residual {rel.validity.residual:.2e}); (E−γ)·A⁻¹: "
                  f"{rel.validity_shifted.valid} ({rel.validity_shifted.residual:.2e})")
    report["total_seconds"] = time.perf_counter() - start
    (RESULTS / "bench_aiap.json").write_text(json.dumps(report, indent=1, default=float))
    print(f"\nwrote {RESULTS / 'bench_aiap.json'} ({report['total_seconds']:.0f}s)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
