"""Exact encoding over a round sphere (``qsa_jax.flow.encode``, ``solver="exact"``) on real meshes.

For each closed genus-0 mesh (unit radius): ``to_sphere`` (the flow, then the projection onto
the best-fit sphere), then ``encode(mesh, sphere=...)`` with the exact solver. Reported: the
reproduction error of ``from_sphere(encoding)`` after a similarity alignment, measured here
with NumPy (Umeyama, area-weighted, written out below: independent of the library's
``procrustes_align``), max and area-weighted RMS over the radius; the roundness of the returned
sphere (max |‖y − c‖ − r| / r); Newton steps and seconds. Baseline measured in the same run:
one plain ``spin_transform`` of the sphere (the decode), so that the encode time is also a ratio;
with ``--fixed`` also the fixed-sphere fit (``solver="fixed"``, the former default) and its error.

Usage: python benchmarks/bench_encode.py [--meshes crane_spot.obj bumpy2 ...] [--fixed] [--progress]
(``bumpy2``, ``bumpy3``: the generated 162- and 642-vertex bumpy spheres of the tests.)
Writes benchmarks/results/bench_encode.json (after every mesh).
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import machine, shared_mesh, unit_radius, write_results  # noqa: E402

import qsa_jax as qsa  # noqa: E402
from qsa_jax.flow import encode, from_sphere, to_sphere  # noqa: E402
from qsa_jax.geometry import vertex_areas  # noqa: E402
from qsa_jax.linalg import ConvergenceError  # noqa: E402


def reproduction_error(decoded, target, mass):
    """(max, RMS) distance / radius after the best similarity (Umeyama, weights ``mass``)."""
    x, y, w = np.asarray(decoded), np.asarray(target), np.asarray(mass) / np.sum(mass)
    mx, my = w @ x, w @ y
    xc, yc = x - mx, y - my
    u, s, vt = np.linalg.svd((w[:, None] * yc).T @ xc)
    d = np.diag([1.0, 1.0, np.sign(np.linalg.det(u @ vt))])
    rot = u @ d @ vt
    scale = np.trace(np.diag(s) @ d) / np.sum(w * np.sum(xc**2, 1))
    err = np.linalg.norm(scale * xc @ rot.T + my - y, axis=1)
    radius = np.max(np.linalg.norm(y - y.mean(0), axis=1))
    return float(err.max() / radius), float(np.sqrt(np.sum(w * err**2)) / radius)


def bumpy(subdivisions: int):
    """The tests' and notebook's bumpy sphere: an icosphere with r = 1 + 0.25 sin(3x) y."""
    import trimesh

    s = trimesh.creation.icosphere(subdivisions)
    v = np.asarray(s.vertices, np.float64)
    return qsa.Mesh(v * (1.0 + 0.25 * np.sin(3 * v[:, 0]) * v[:, 1])[:, None],
                    np.asarray(s.faces))


def run(name, fixed, progress):
    if name.startswith("bumpy"):  # bumpy2 (162 V), bumpy3 (642 V): generated
        mesh = bumpy(int(name[5:]))
    else:
        mesh = shared_mesh(name)
    if mesh is None:
        return None
    mesh = unit_radius(mesh)
    row = {"mesh": name, "V": mesh.n_vertices, "load_start": machine()["load_average"]}
    t = time.perf_counter()
    sphere = to_sphere(mesh, strict=True)
    row.update(to_sphere_seconds=time.perf_counter() - t, to_sphere_steps=sphere.steps)
    from_sphere(sphere, np.zeros(mesh.n_vertices))  # compile the decode for this size
    t = time.perf_counter()
    from_sphere(sphere, np.zeros(mesh.n_vertices))
    row["baseline_spin_seconds"] = time.perf_counter() - t
    t = time.perf_counter()
    try:
        enc = encode(mesh, sphere=sphere, progress=progress)
    except ConvergenceError as exc:  # a named failure is a result
        row["exact_error"] = f"{type(exc).__name__}: {exc}"[:300]
        row["exact_error_seconds"] = time.perf_counter() - t
    else:
        seconds = time.perf_counter() - t
        y = np.asarray(enc.sphere) - np.asarray(sphere.centre)
        decoded = from_sphere(enc, enc.rho).vertices
        err_max, err_rms = reproduction_error(decoded, mesh.vertices, vertex_areas(mesh))
        row["exact"] = {"max_error": err_max, "rms_error": err_rms, "steps": enc.steps,
                        "seconds": seconds,
                        "ratio_to_spin": seconds / row["baseline_spin_seconds"],
                        "roundness": float(np.max(np.abs(np.linalg.norm(y, axis=1)
                                                         - sphere.radius)) / sphere.radius),
                        "library_max_error": enc.max_error}
    if fixed:
        t = time.perf_counter()
        old = encode(mesh, sphere=sphere, solver="fixed")
        e_max, e_rms = reproduction_error(from_sphere(old, old.rho).vertices, mesh.vertices,
                                          vertex_areas(mesh))
        row["fixed"] = {"max_error": e_max, "rms_error": e_rms, "steps": old.steps,
                        "seconds": time.perf_counter() - t}
    row["load_end"] = machine()["load_average"]
    return row


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--meshes", nargs="*", default=["crane_spot.obj"])
    ap.add_argument("--fixed", action="store_true",
                    help="also the fixed-sphere fit (solver='fixed') as a baseline (minutes)")
    ap.add_argument("--progress", action="store_true", help="print every continuation step")
    args = ap.parse_args()
    args.progress = True if args.progress else None
    results = {"machine": machine(), "qsa_jax": qsa.__file__, "meshes": []}
    print("machine", results["machine"], flush=True)
    for name in args.meshes:
        row = run(name, args.fixed, args.progress)
        if row is None:
            continue
        results["meshes"].append(row)
        print(name, row, flush=True)
        write_results("bench_encode.json", results)
    results["machine_end"] = machine()
    print("wrote", write_results("bench_encode.json", results))


if __name__ == "__main__":
    main()
