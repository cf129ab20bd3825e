"""Benchmark qsa_jax.viz.render_mesh against naive matplotlib rendering.

Meshes: trimesh icospheres with 5, 6, 7 subdivisions (20,480 / 81,920 /
327,680 faces) and, if present, ``../shared/data/cyberware_igea.ply`` (268,686
faces, relative to the repository root). Each is rendered to an 800 x 800 PNG
buffer with scalar = z (per vertex) and a colour bar.

Columns (seconds, best of 3-5 runs, all measured in this run):

* ``viz``: ``render_mesh`` with its defaults (2 x 2 supersampling).
* ``viz_aa1``: ``render_mesh(..., antialias=1)`` (no anti-aliasing).
* ``painter``: the painter's-algorithm alternative that viz.py's docstring
  argues against, implemented here as carefully as we could (back-face cull,
  depth sort, Lambert-shaded face colours, one ``PolyCollection``,
  ``antialiased=False``, edges in the face colour).
* ``baseline``: the naive matplotlib way, ``mpl_toolkits.mplot3d``'s
  ``plot_trisurf`` with a colour map (20k and 80k faces only; it is slow).

``speedup`` = baseline / viz. JSON goes to ``benchmarks/results/bench_viz.json``.

Run: ``python benchmarks/bench_viz.py`` (about 1-2 minutes on 2 cores).
"""

from __future__ import annotations

import json
import os
import platform
import sys
import time
from pathlib import Path

import matplotlib
import numpy as np
import trimesh
from matplotlib import colormaps
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.collections import PolyCollection
from matplotlib.colors import Normalize
from matplotlib.figure import Figure

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
from qsa_jax.viz import render_mesh  # noqa: E402

SIZE = 800
DPI = 100
IGEA = ROOT.parent / "shared" / "data" / "cyberware_igea.ply"
OUT = ROOT / "benchmarks" / "results" / "bench_viz.json"


def best_of(fn, repeats):
    """Best wall-clock and best CPU (process) time of ``repeats`` runs.

    CPU time is reported too because the machine may be shared: it is less
    sensitive to other processes than wall time.
    """
    wall, cpu = [], []
    for _ in range(repeats):
        t, c = time.perf_counter(), time.process_time()
        fn()
        wall.append(time.perf_counter() - t)
        cpu.append(time.process_time() - c)
    return min(wall), min(cpu)


def painter_render(v, f, s):
    """Painter's algorithm with one PolyCollection (front view, z up)."""
    fig = Figure(figsize=(SIZE / DPI, SIZE / DPI), dpi=DPI)
    canvas = FigureCanvasAgg(fig)
    ax = fig.add_axes([0.0, 0.0, 0.85, 1.0])
    ax.set_axis_off()
    xy = v[:, [0, 2]]  # front view: x right, z up, depth along +y
    tri = xy[f]
    e1, e2 = tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]
    front = e1[:, 0] * e2[:, 1] - e1[:, 1] * e2[:, 0] > 0
    depth = v[f, 1].mean(axis=1)
    idx = np.flatnonzero(front)
    idx = idx[np.argsort(-depth[idx])]  # far (large y) first
    n = np.cross(v[f[idx, 1]] - v[f[idx, 0]], v[f[idx, 2]] - v[f[idx, 0]])
    n /= np.linalg.norm(n, axis=1, keepdims=True)
    light = np.array([-0.35, -1.0, 0.45]) / np.linalg.norm([-0.35, -1.0, 0.45])
    inten = 0.35 + 0.65 * np.clip(n @ light, 0, 1)
    norm = Normalize(s.min(), s.max())
    cols = colormaps["viridis"](norm(s[f[idx]].mean(axis=1)))
    cols[:, :3] *= inten[:, None]
    pc = PolyCollection(tri[idx], facecolors=cols, edgecolors=cols, linewidths=0.3,
                        antialiaseds=False)
    ax.add_collection(pc)
    lo, hi = xy.min(axis=0), xy.max(axis=0)
    c, r = 0.5 * (lo + hi), 0.52 * (hi - lo).max()
    ax.set_xlim(c[0] - r, c[0] + r)
    ax.set_ylim(c[1] - r, c[1] + r)
    ax.set_aspect("equal")
    cax = fig.add_axes([0.88, 0.15, 0.025, 0.7])
    fig.colorbar(matplotlib.cm.ScalarMappable(norm=norm, cmap="viridis"), cax=cax)
    canvas.draw()
    return np.asarray(canvas.buffer_rgba())


def trisurf_render(v, f, s):
    """The naive way: mplot3d plot_trisurf (colours by face z, shaded)."""
    fig = Figure(figsize=(SIZE / DPI, SIZE / DPI), dpi=DPI)
    canvas = FigureCanvasAgg(fig)
    ax = fig.add_subplot(projection="3d")
    surf = ax.plot_trisurf(v[:, 0], v[:, 1], v[:, 2], triangles=f, cmap="viridis",
                           linewidth=0, antialiased=False)
    ax.view_init(elev=0, azim=-90)
    ax.set_axis_off()
    fig.colorbar(surf, ax=ax, shrink=0.7)
    canvas.draw()
    return np.asarray(canvas.buffer_rgba())


def meshes():
    for sub in (5, 6, 7):
        m = trimesh.creation.icosphere(sub)
        yield f"icosphere({sub})", np.asarray(m.vertices), np.asarray(m.faces)
    if IGEA.exists():
        m = trimesh.load(IGEA, process=False)
        # Igea is y-up; rotate to z-up so every renderer shows the face.
        v = np.asarray(m.vertices)[:, [0, 2, 1]] * np.array([1, -1, 1])
        yield "cyberware_igea", v, np.asarray(m.faces)
    else:
        print(f"(skipping Igea: {IGEA} not found)")


def main():
    # Warm-up: fonts, colour maps, first Agg renderer.
    w = trimesh.creation.icosphere(2)
    render_mesh(w.vertices, w.faces, w.vertices[:, 2])
    painter_render(np.asarray(w.vertices), np.asarray(w.faces), w.vertices[:, 2])

    rows = []
    for name, v, f in meshes():
        s = v[:, 2].copy()
        nf = len(f)
        rep = 5 if nf < 200_000 else 3
        row = {"mesh": name, "vertices": int(len(v)), "faces": int(nf)}
        runs = {
            "viz": (lambda: render_mesh(v, f, s, size=(SIZE, SIZE), dpi=DPI), rep),
            "viz_aa1": (
                lambda: render_mesh(v, f, s, size=(SIZE, SIZE), dpi=DPI, antialias=1), rep
            ),
            "painter": (lambda: painter_render(v, f, s), rep),
        }
        if nf <= 100_000:
            runs["baseline"] = (lambda: trisurf_render(v, f, s), 3)
        for key, (fn, n) in runs.items():
            row[f"{key}_s"], row[f"{key}_cpu_s"] = best_of(fn, n)
        row.setdefault("baseline_s", None)
        row.setdefault("baseline_cpu_s", None)
        b = row["baseline_s"]
        row["speedup"] = None if b is None else b / row["viz_s"]
        row["speedup_vs_painter"] = row["painter_s"] / row["viz_s"]
        bc = row["baseline_cpu_s"]
        row["speedup_cpu"] = None if bc is None else bc / row["viz_cpu_s"]
        row["speedup_vs_painter_cpu"] = row["painter_cpu_s"] / row["viz_cpu_s"]
        rows.append(row)
        print(f"done {name}", flush=True)

    for unit, sfx in (("wall-clock", "_s"), ("CPU (process)", "_cpu_s")):
        print(f"\n{unit} seconds, best of 3-5 runs, {SIZE}x{SIZE} px")
        hdr = f"{'mesh':<16}{'faces':>8}{'viz':>8}{'viz aa=1':>10}{'painter':>9}" \
              f"{'trisurf':>9}{'trisurf/viz':>12}{'painter/viz':>12}"
        print(hdr)
        print("-" * len(hdr))
        for r in rows:
            viz, base = r["viz" + sfx], r["baseline" + sfx]
            b_txt = f"{base:.3f}" if base is not None else "-"
            sp = f"{base / viz:.2f}x" if base is not None else "-"
            print(f"{r['mesh']:<16}{r['faces']:>8}{viz:>8.3f}{r['viz_aa1' + sfx]:>10.3f}"
                  f"{r['painter' + sfx]:>9.3f}{b_txt:>9}{sp:>12}"
                  f"{r['painter' + sfx] / viz:>11.2f}x")

    OUT.parent.mkdir(parents=True, exist_ok=True)
    meta = {
        "image": [SIZE, SIZE],
        "dpi": DPI,
        "timing": "best of 3-5 runs; *_s wall-clock, *_cpu_s process CPU time",
        "load_average_at_end": os.getloadavg(),
        "baseline": "mpl_toolkits.mplot3d plot_trisurf, faces <= 100k only",
        "python": platform.python_version(),
        "numpy": np.__version__,
        "matplotlib": matplotlib.__version__,
        "machine": platform.machine(),
        "cpus": os.cpu_count(),
    }
    OUT.write_text(json.dumps({"meta": meta, "results": rows}, indent=2) + "\n")
    print(f"wrote {OUT.relative_to(ROOT)}")


if __name__ == "__main__":
    main()
