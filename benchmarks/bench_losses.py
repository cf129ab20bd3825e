"""Memory and time of the correspondence-free losses (qsa_jax.losses) up to 100k points.

Issue 11 asks that the Chamfer and varifold losses, value *and* gradient, stay within memory
at 100k points. Each (loss, size) runs in its own subprocess, so its peak resident memory
(``ru_maxrss``) is its own; the baseline, measured in the same run, is the dense computation a
user would write first: ``scipy.spatial.distance.cdist`` (Chamfer) and the full ``F × F``
kernel matrix in NumPy (varifold). The dense baselines run only where their ``N²`` matrix
fits (≤ 10k); at 100k the table gives the memory that matrix would need instead.

Surfaces: a UV sphere with about ``N`` faces (varifold: ``N`` face elements) and its vertices
jittered by 1 % as the other argument (Chamfer: ``N`` vertices against ``N`` vertices).

Writes benchmarks/results/bench_losses.json. Run:  python benchmarks/bench_losses.py [--quick]
"""

from __future__ import annotations

import argparse
import json
import resource
import subprocess
import sys
import time

import numpy as np

from _common import machine, write_results

SIZES = {"chamfer": (1_000, 10_000, 100_000), "varifold": (1_000, 10_000)}
#: --full adds the varifold at 100k faces: memory O(chunk · N), but time O(N²): ~1 h here
FULL = {"varifold": (100_000,)}
DENSE_MAX = 10_000  # the dense N×N baseline needs 8 N² bytes: 0.8 GB at 10k, 80 GB at 100k


def _surface(n: int, per: str, seed: int = 0):
    """A UV sphere with about n faces (per="face") or n vertices (per="vertex")."""
    import trimesh

    side = max(int(round(np.sqrt(n / (3.9 if per == "face" else 1.95)))), 4)
    s = trimesh.creation.uv_sphere(count=[side, side])
    v, f = np.asarray(s.vertices, float), np.asarray(s.faces)
    keep = np.unique(f)  # uv_sphere can leave unused pole copies
    remap = np.full(len(v), -1)
    remap[keep] = np.arange(len(keep))
    v, f = v[keep], remap[f]
    rng = np.random.default_rng(seed)
    return v, f, v + 0.01 * rng.standard_normal(v.shape)


def _child(loss: str, n: int, dense: bool) -> dict:
    """Runs in a subprocess: one value-and-gradient evaluation, timed after compilation."""
    import jax
    import jax.numpy as jnp

    import qsa_jax  # noqa: F401  (float64)
    from qsa_jax import Mesh
    from qsa_jax.losses import chamfer_distance, surface_elements, varifold_distance

    v, f, y = _surface(n, "vertex" if loss == "chamfer" else "face")
    if loss == "chamfer":
        if dense:
            from scipy.spatial.distance import cdist

            def run():
                d = cdist(v, y, "sqeuclidean")
                return 0.5 * d.min(1).mean() + 0.5 * d.min(0).mean()
        else:
            vg = jax.value_and_grad(lambda x: chamfer_distance(x, jnp.asarray(y), normalize=False))

            def run():
                val, g = vg(jnp.asarray(v))
                return float(jax.block_until_ready(val)) + 0.0 * float(g[0, 0])
        size = len(v)
    else:
        target = Mesh(y, f, validate=False)
        if dense:
            c1, a1, u1 = (np.asarray(e) for e in surface_elements(Mesh(v, f, validate=False)))
            c2, a2, u2 = (np.asarray(e) for e in surface_elements(target))

            def product(ca, aa, ua, cb, ab, ub, sigma=0.1, sn=0.5):
                d2 = ((ca[:, None, :] - cb[None, :, :]) ** 2).sum(-1)
                k = np.exp(-d2 / sigma**2) * np.exp(2.0 * (ua @ ub.T - 1.0) / sn**2)
                return aa @ k @ ab

            def run():
                return (product(c1, a1, u1, c1, a1, u1) - 2 * product(c1, a1, u1, c2, a2, u2)
                        + product(c2, a2, u2, c2, a2, u2))
        else:
            topology = Mesh(v, f, validate=False).topology
            vg = jax.jit(jax.value_and_grad(lambda x: varifold_distance(
                Mesh(x, topology, validate=False), target, normalize=False)))

            def run():
                val, g = vg(jnp.asarray(v))
                return float(jax.block_until_ready(val)) + 0.0 * float(g[0, 0])
        size = len(f)
    start = time.perf_counter()
    value = run()  # includes compilation
    first = time.perf_counter() - start
    start = time.perf_counter()
    again = run()
    seconds = time.perf_counter() - start
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0  # KiB on Linux -> MiB
    return dict(loss=loss, method="dense" if dense else "qsa_jax", size=int(size),
                value=float(value), repeat_value=float(again), first_seconds=first,
                seconds=seconds, peak_mib=peak, gradient=not dense)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="sizes 1k and 10k only")
    parser.add_argument("--full", action="store_true", help="also the varifold at 100k faces (~1 h)")
    parser.add_argument("--child", nargs=3, metavar=("LOSS", "N", "DENSE"), help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    if args.child:
        loss, n, dense = args.child
        print(json.dumps(_child(loss, int(n), dense == "1")))
        return 0
    info = machine()
    print(f"machine: {info}")
    rows = []
    sizes = {loss: tuple(n for n in SIZES[loss] + (FULL.get(loss, ()) if args.full else ())
                         if not (args.quick and n > DENSE_MAX)) for loss in SIZES}
    for loss in ("chamfer", "varifold"):
        for n in sizes[loss]:
            for dense in ((False, True) if n <= DENSE_MAX else (False,)):
                cmd = [sys.executable, __file__, "--child", loss, str(n), "1" if dense else "0"]
                out = subprocess.run(cmd, capture_output=True, text=True)
                if out.returncode != 0:
                    print(out.stderr[-2000:])
                    raise SystemExit(f"{loss} at {n} ({'dense' if dense else 'qsa_jax'}) failed")
                row = json.loads(out.stdout.strip().splitlines()[-1])
                row["requested"] = n
                row["dense_matrix_gib"] = 8.0 * row["size"] ** 2 / 2**30
                rows.append(row)
                print(f"{loss:9s} {row['method']:8s} size {row['size']:7d}  value+grad "
                      f"{row['seconds']:8.3f} s (first {row['first_seconds']:7.2f} s)  peak "
                      f"{row['peak_mib']:8.1f} MiB  (an N×N float64 matrix: "
                      f"{row['dense_matrix_gib']:.2f} GiB)", flush=True)
    for loss in ("chamfer", "varifold"):
        for n in sizes[loss]:
            pair = {r["method"]: r for r in rows if r["loss"] == loss and r["requested"] == n}
            if {"dense", "qsa_jax"} <= set(pair):
                a, b = pair["qsa_jax"], pair["dense"]
                print(f"{loss} at {a['size']}: value agrees to "
                      f"{abs(a['value'] - b['value']) / abs(b['value']):.1e}; time ratio "
                      f"qsa_jax (with gradient) / dense (value only) {a['seconds'] / b['seconds']:.2f}; "
                      f"memory ratio {a['peak_mib'] / b['peak_mib']:.2f}")
    print(f"load average at the end: {machine()['load_average']}")
    path = write_results("bench_losses.json", dict(machine=info, rows=rows,
                                                   load_end=machine()["load_average"]))
    print(f"wrote {path}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
