"""Flow-to-sphere benchmark: conformal Willmore flow (qsa_jax.flow) against cMCF in one run.

For each closed genus-0 mesh, both flows start from the input: ``willmore_flow`` (τ = 1,
backtracking, a step budget) and conformalised mean curvature flow (Kazhdan et al. 2012,
``benchmarks/_cmcf.py``, SciPy SuperLU, δ = 1e-2 of the area). Reported per method: roundness
(max radial deviation from the best-fit sphere / radius) after each step, the steps and wall
time to the *common* roundness (the worse of the two methods' best, so both reach it), W/4π − 1
(flow), monotone W, mean and max corner-angle distortion against the input, the smallest angle
before and after, the Poisson (integrability) residual; the time ratio flow / cMCF. The flow's
times are after a one-step warm-up call (JIT compilation for the mesh size, reported as
``first_call_seconds``). Spot is also
encoded on its flowed sphere (``--encode``: ``encode(solver="fixed")``, the fit's Newton on
the fixed sphere, continuation along the flow; the exact solver: ``bench_encode.py``)
and the round-trip errors reported; with ``--figures`` the flow strip and the Fig. 3.3 family
are drawn into docs/figures/.

``--compare-shift`` also times the flow without the predicted eigensolve shifts
(``_curvature_flow(predict_shift=False)``) in the same run, before the shifted one; both start
from cleared linalg caches, and the linalg counters (factorisations, solves) are recorded.

Usage: python benchmarks/bench_flow.py [--quick] [--encode [--figures]] [--meshes ...] [--out F]
                                       [--compare-shift]
Writes benchmarks/results/bench_flow.json (after every mesh).
"""

from __future__ import annotations

import argparse
import functools
import json
import os
import sys
import time
from pathlib import Path

import numpy as np

import qsa_jax as qsa
from qsa_jax.flow import (FlowError, _closing_projection, _distortion, encode, eigen_family,
                          sphere_projection, willmore_energy, willmore_flow)
from qsa_jax.geometry import mean_curvature
from qsa_jax.linalg import ConvergenceError, FactorizationError

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "benchmarks"))
from _cmcf import cmcf, sphere_deviation  # noqa: E402

DATA = Path(os.environ.get("QSA_SHARED_DATA", ROOT.parent / "shared" / "data"))
OUT = ROOT / "benchmarks" / "results" / "bench_flow.json"
# every closed genus-0 shared mesh but igea (134k vertices: beyond this machine's budget)
MESHES = ["crane_spot.obj", "crane_blub.obj", "stanford_bunny_closed.off", "tosca_wolf0.off",
          "tosca_wolf1.off", "tosca_wolf2.off", "stanford_armadillo.obj"]


def corner_angles_np(v, f):
    out = []
    for k in range(3):
        a, b = v[f[:, (k + 1) % 3]] - v[f[:, k]], v[f[:, (k + 2) % 3]] - v[f[:, k]]
        out.append(np.arctan2(np.linalg.norm(np.cross(a, b), axis=1), np.einsum("ij,ij->i", a, b)))
    return np.degrees(np.stack(out, 1))


def first_reach(roundness, seconds, target):
    hit = np.flatnonzero(np.asarray(roundness) <= target)
    return (None, None) if hit.size == 0 else (int(hit[0]), float(seconds[hit[0]]))


def finish(mesh, x, seconds_so_far, steps_so_far):
    """Project a state of ``mesh`` onto its sphere (to_sphere's last step) and measure it."""
    v0, f = np.asarray(mesh.vertices), mesh.faces
    state = mesh.with_vertices(x)
    t = time.perf_counter()
    proj = sphere_projection(state)
    y = np.asarray(proj.vertices)
    dt = time.perf_counter() - t
    ang = np.abs(corner_angles_np(y, f) - corner_angles_np(v0, f))
    return {"steps": steps_so_far + 1, "seconds": seconds_so_far + dt, "projection_seconds": dt,
            "roundness": sphere_deviation(y), "roundness_before": sphere_deviation(x),
            "projection_angle_change_mean": float(
                np.abs(corner_angles_np(y, f) - corner_angles_np(x, f)).mean()),
            "angle_distortion_mean": float(ang.mean()), "angle_distortion_max": float(ang.max()),
            "min_angle_after": float(corner_angles_np(y, f).min()),
            "w_excess": float(willmore_energy(mesh.with_vertices(y))) / (4 * np.pi) - 1}


def profile_step(mesh):
    """Seconds per stage of one flow step's spin transform on ``mesh`` (call once to compile).

    The stages run one after another here (``progress=``), not as the flow's one compiled
    program, so their sum is above a flow step's spin time; the shares are what it shows."""
    stages = {}
    qsa.linalg.reset_counters()
    rho = _closing_projection(mesh, -0.125 * mean_curvature(mesh))
    t = time.perf_counter()
    qsa.spin_transform(mesh, rho, normalize="none", placement="area", tol=1e-7, max_steps=1000,
                       progress=lambda e: stages.__setitem__(e.stage, e.seconds))
    stages["total"] = time.perf_counter() - t
    t = time.perf_counter()
    _distortion(mesh, mesh)
    willmore_energy(mesh)
    stages["diagnostics (distortion, W)"] = time.perf_counter() - t
    stages["counters"] = dict(qsa.linalg.counters())
    return stages


def timed_flow(mesh, flow_steps, predict_shift=True):
    """``willmore_flow`` from cleared linalg caches (no result-cache hit on the warm-up's first
    step), with or without the predicted eigensolve shifts; ``(path, seconds, counters)``."""
    import qsa_jax.flow as flow_module

    base = flow_module._curvature_flow
    qsa.linalg.clear_cache()
    qsa.linalg.reset_counters()
    flow_module._curvature_flow = functools.partial(base, predict_shift=predict_shift)
    try:
        t = time.perf_counter()
        path = willmore_flow(mesh, max_steps=flow_steps, tol=None)
        seconds = time.perf_counter() - t
    finally:
        flow_module._curvature_flow = base
    return path, seconds, qsa.linalg.counters()


def run(name, flow_steps, cmcf_steps, project_at, compare_shift=False):
    mesh = qsa.load_mesh(DATA / name)
    v0, f = np.asarray(mesh.vertices), mesh.faces
    ang0 = corner_angles_np(v0, f)
    # one step first, untimed in the comparison: it compiles the spin transform for this size
    t = time.perf_counter()
    willmore_flow(mesh, max_steps=1, tol=None)
    compile_seconds = time.perf_counter() - t
    try:  # compiles the projection for this size too (the input itself may fold: no matter)
        sphere_projection(mesh)
    except FlowError:
        pass
    unshifted = None
    if compare_shift:  # the flow without the predicted shifts, in the same run, first
        path_u, seconds_u, counts_u = timed_flow(mesh, flow_steps, predict_shift=False)
        unshifted = dict(total_seconds=seconds_u, steps=path_u.steps, rejected=path_u.rejected,
                         seconds=np.asarray(path_u.seconds).tolist(),
                         roundness=np.asarray(path_u.roundness).tolist(),
                         factorizations=counts_u["factorizations"], solves=counts_u["solves"],
                         load=os.getloadavg()[0])
    path, flow_total, counts = timed_flow(mesh, flow_steps)
    t = time.perf_counter()
    cm = cmcf(v0, f, delta=1e-2, max_steps=cmcf_steps)
    cm_total = time.perf_counter() - t
    cm_ang = np.abs(corner_angles_np(cm["vertices"][-1], f) - ang0)
    r_flow, r_cm = np.asarray(path.roundness), np.asarray(cm["roundness"])
    common = max(r_flow.min(), r_cm.min()) * 1.0001
    fs, ft = first_reach(r_flow, np.asarray(path.seconds), common)
    cs, ct = first_reach(r_cm, cm["seconds"], common)
    w = np.asarray(path.willmore)
    row = {
        "mesh": name, "V": mesh.n_vertices,
        "common_roundness": float(common),
        "flow": {"first_call_seconds": compile_seconds, "steps_to_common": fs, "seconds_to_common": ft, "total_seconds": flow_total,
                 "steps": path.steps, "rejected": path.rejected,
                 "roundness": r_flow.tolist(), "w_excess": (w / (4 * np.pi) - 1).tolist(),
                 "w_monotone": bool(np.all(np.diff(w) < 0)),
                 "angle_distortion_mean": float(path.angle_distortion_mean[-1]),
                 "angle_distortion_max": float(path.angle_distortion_max[-1]),
                 "area_distortion": float(path.area_distortion[-1]),
                 "min_angle_before": float(path.min_angle[0]),
                 "min_angle_after": float(path.min_angle[-1]),
                 "poisson_residual_max": float(np.max(np.asarray(path.residual))),
                 "poisson_residual_last": float(path.residual[-1]),
                 "area_ratio": np.asarray(path.area_ratio).tolist(),
                 "seconds": np.asarray(path.seconds).tolist(),
                 "tau": np.asarray(path.tau).tolist()},
        "cmcf": {"steps_to_common": cs, "seconds_to_common": ct, "total_seconds": cm_total,
                 "steps": cm["steps"], "roundness": r_cm.tolist(),
                 "angle_distortion_mean": float(cm_ang.mean()),
                 "angle_distortion_max": float(cm_ang.max()),
                 "min_angle_after": float(corner_angles_np(cm["vertices"][-1], f).min())},
    }
    row["time_ratio_flow_over_cmcf"] = (ft / ct) if (ft is not None and ct) else None
    row["flow"].update(factorizations=counts["factorizations"], solves=counts["solves"],
                       shift_fallbacks=counts["shift_fallbacks"], load=os.getloadavg()[0])
    if unshifted is not None:
        us, uf = first_reach(np.asarray(path_u.roundness), np.asarray(path_u.seconds), common)
        unshifted.update(steps_to_common=us, seconds_to_common=uf,
                         time_ratio_flow_over_cmcf=(uf / ct) if (uf is not None and ct) else None)
        row["flow_unshifted"] = unshifted
        row["shift_speedup_total"] = unshifted["total_seconds"] / flow_total
    # round (≤ 1e-4): each method until its roundness ≤ project_at, then to_sphere's projection
    # (the flow's prefix is exactly to_sphere's flow: same options, stopped at project_at)
    row["project_at"] = project_at
    k, tk = first_reach(r_flow, np.asarray(path.seconds), project_at)
    row["flow_round"] = None if k is None else finish(mesh, np.asarray(path.vertices[k]), tk, k)
    k, tk = first_reach(r_cm, cm["seconds"], project_at)
    row["cmcf_round"] = None if k is None else finish(mesh, cm["vertices"][k], tk, k)
    if row["flow_round"] and row["cmcf_round"]:
        row["time_ratio_to_round"] = row["flow_round"]["seconds"] / row["cmcf_round"]["seconds"]
    if (row["flow_round"] is None or row["flow_round"]["steps"] > flow_steps) \
            and mesh.n_vertices < 10000:
        # the thin-part case (bunny ears): a looser residual rule lets τ grow
        t = time.perf_counter()
        loose = willmore_flow(mesh, max_steps=flow_steps, tol=None, max_residual=0.1,
                              round_tol=project_at)
        k, tk = first_reach(np.asarray(loose.roundness), np.asarray(loose.seconds), project_at)
        row["flow_round_max_residual_0.1"] = None if k is None else dict(
            finish(mesh, np.asarray(loose.vertices[k]), tk, k), tau=np.asarray(loose.tau).tolist(),
            rejected=loose.rejected, poisson_residual_max=float(np.max(np.asarray(loose.residual))))
        row["flow_round_max_residual_0.1_total_seconds"] = time.perf_counter() - t
    if mesh.n_vertices > 20000:
        profile_step(path.frame(1))  # compiles the staged (non-fused) pipeline
        row["profile_step"] = profile_step(path.frame(2))
    return mesh, path, row


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--quick", action="store_true", help="spot and bunny only, fewer steps")
    ap.add_argument("--encode", action="store_true",
                    help="also encode spot on its flowed sphere (minutes)")
    ap.add_argument("--figures", action="store_true", help="with --encode: draw docs/figures")
    ap.add_argument("--out", default=str(OUT))
    ap.add_argument("--meshes", nargs="*")
    ap.add_argument("--compare-shift", action="store_true",
                    help="also time the flow without its predicted eigensolve shifts")
    ap.add_argument("--project-at", type=float, default=0.05,
                    help="roundness at which to_sphere projects onto the sphere")
    args = ap.parse_args()
    names = args.meshes or (MESHES[:1] + MESHES[2:3] if args.quick else MESHES)
    results = {"load_before": os.getloadavg(), "cpus": os.cpu_count(), "meshes": []}
    print("load", results["load_before"], flush=True)
    for name in names:
        try:
            mesh, path, row = run(name, 6 if args.quick else 10, 40 if args.quick else 100,
                                  args.project_at, args.compare_shift)
        except FlowError as exc:  # a named failure is a result: record it and go on
            results["meshes"].append({"mesh": name, "flow_error": str(exc)})
            print(f"{name}: {type(exc).__name__}: {exc}", flush=True)
            write(results, Path(args.out))
            continue
        results["meshes"].append(row)
        fl, cm = row["flow"], row["cmcf"]
        print(f"{name:28s} V={row['V']:6d} common roundness {row['common_roundness']:.3g}: "
              f"flow {fl['steps_to_common']} steps {fl['seconds_to_common']}s, "
              f"cMCF {cm['steps_to_common']} steps {cm['seconds_to_common']}s, ratio "
              f"{row['time_ratio_flow_over_cmcf']}; flow final roundness {fl['roundness'][-1]:.3g}"
              f" W/4pi-1 {fl['w_excess'][-1]:.3g} monotone {fl['w_monotone']} angle "
              f"{fl['angle_distortion_mean']:.2f}/{fl['angle_distortion_max']:.1f} deg (cMCF "
              f"{cm['angle_distortion_mean']:.2f}/{cm['angle_distortion_max']:.1f}) min angle "
              f"{fl['min_angle_before']:.2f}->{fl['min_angle_after']:.2f} (cMCF "
              f"{cm['min_angle_after']:.2f}) residual {fl['poisson_residual_max']:.2g}",
              flush=True)
        for key in ("flow_round", "cmcf_round", "flow_round_max_residual_0.1"):
            if key in row:
                r = row[key]
                print(f"    {key}: " + ("not within project_at" if r is None else
                      f"{r['steps']} steps {r['seconds']:.2f}s roundness {r['roundness']:.2g} "
                      f"(from {r['roundness_before']:.3g}; projection moved angles "
                      f"{r['projection_angle_change_mean']:.3f} deg mean) angle distortion "
                      f"{r['angle_distortion_mean']:.2f}/{r['angle_distortion_max']:.1f} min angle "
                      f"{r['min_angle_after']:.2f} W/4pi-1 {r['w_excess']:.3g}"), flush=True)
        if "flow_unshifted" in row:
            u = row["flow_unshifted"]
            print(f"    flow {fl['steps']} steps {fl['total_seconds']:.2f}s "
                  f"({fl['factorizations']} factorisations, {fl['solves']} solves, "
                  f"{fl['shift_fallbacks']} shift "
                  f"fallbacks, load {fl['load']:.1f}); without the predicted shifts {u['steps']} "
                  f"steps {u['total_seconds']:.2f}s ({u['factorizations']} factorisations, "
                  f"{u['solves']} solves, load {u['load']:.1f}): speed-up "
                  f"{row['shift_speedup_total']:.3f}; to the common roundness flow/cMCF "
                  f"{row['time_ratio_flow_over_cmcf']} (unshifted "
                  f"{u['time_ratio_flow_over_cmcf']})", flush=True)
        if "time_ratio_to_round" in row:
            print(f"    time to round flow/cMCF {row['time_ratio_to_round']:.3g}", flush=True)
        if "profile_step" in row:
            print("    profile of one step:", row["profile_step"], flush=True)
        write(results, Path(args.out))
        if name == "crane_spot.obj" and args.encode:
            t = time.perf_counter()
            from qsa_jax.flow import SphereResult, _best_sphere

            centre, radius = _best_sphere(np.asarray(path.vertices[-1]))
            sph = SphereResult(vertices=path.vertices[-1], centre=centre, radius=radius,
                               roundness=float(path.roundness[-1]),
                               flow_roundness=float(path.roundness[-1]),
                               willmore_excess=fl["w_excess"][-1], steps=path.steps,
                               projected=False, angle_change_mean=0.0, angle_change_max=0.0,
                               converged=False, path=path)
            encode_spot(mesh, sph, False, results, args.out)
            sphere = path.mesh
            # the reachable case: a spin transformation of the flowed sphere, encoded back
            x, y, z = np.asarray(sphere.vertices).T / np.max(np.abs(sphere.vertices))
            target = qsa.spin_transform(sphere, 3.0 * np.sin(2 * x) * y).mesh
            t = time.perf_counter()
            enc2 = encode(target, sphere=sphere, solver="fixed")
            results["spot_sphere_round_trip"] = {"distance": enc2.distance,
                                                 "max_error": enc2.max_error,
                                                 "solver": enc2.solver, "steps": enc2.steps,
                                                 "seconds": time.perf_counter() - t}
            print("spin(spot sphere, rho) encoded back:", results["spot_sphere_round_trip"],
                  flush=True)
            write(results, Path(args.out))
            if args.figures:
                from qsa_jax.viz import render_flow_strip, render_grid

                fig = ROOT / "docs" / "figures"
                titles = [f"step {k}: W/4π−1={e:.3f}" for k, e in enumerate(fl["w_excess"])]
                render_flow_strip(path.vertices, mesh.faces, titles=titles,
                                  path=fig / "flow_spot.png")
                fam = eigen_family(sphere, enc2.rho, k=4)
                items = [(np.asarray(sphere.vertices), mesh.faces)] + [
                    (np.asarray(v), mesh.faces) for v in fam.vertices]
                render_grid(items, path=fig / "fig3_3_family_spot.png", view="iso",
                            panel_size=(300, 300), colorbar=False,
                            titles=["sphere"] + [f"(ρ+γ_{k})|df|, γ={g:.3g}"
                                                 for k, g in enumerate(fam.eigenvalues)],
                            title="Fig. 3.3 on spot's flowed sphere: the family ρ + γ_k")

            encode_spot(mesh, sph, True, results, args.out)
    results["load_after"] = os.getloadavg()
    write(results, Path(args.out))
    print("load", results["load_before"], "->", results["load_after"], "wrote", args.out)


def encode_spot(mesh, sphere, continuation, results, out):
    key = f"spot_encode_continuation_{continuation}"
    t = time.perf_counter()
    try:
        enc = encode(mesh, sphere=sphere, solver="fixed", continuation=continuation)
        results[key] = {"distance": enc.distance, "max_error": enc.max_error,
                        "solver": enc.solver, "steps": enc.steps,
                        "seconds": time.perf_counter() - t}
    except (ConvergenceError, FactorizationError) as exc:
        results[key] = {"error": f"{type(exc).__name__}: {exc}"[:300]}
    print("spot encode on its flowed sphere:", key, results[key], flush=True)
    write(results, Path(out))


def write(results, out: Path):
    # after every mesh, atomically: a long run that is stopped keeps what it measured
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.with_suffix(".json.tmp")
    tmp.write_text(json.dumps(results, indent=1))
    os.replace(tmp, out)


if __name__ == "__main__":
    main()
