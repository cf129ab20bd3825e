"""Shape collections: one job of the library over many meshes, on Dask (``dask.distributed``).

:func:`run_batch` runs a job (:data:`JOBS`) over a collection of mesh files (folders or
lists; pairs of source and target for ``fit``) as one Dask task per mesh, on a local cluster
of worker processes (default) or on an existing cluster (``scheduler=ADDRESS``). Tasks are
prioritised by input size, so the largest meshes start first.

Jobs
----
``info``       :func:`qsa_jax.mesh_info` (V, F, genus, area, orientation, ...).
``curvature``  mean curvature ``H`` and the half-density ``H|df|`` (Eq. 4.9–4.12).
``spectrum``   Laplace–Beltrami eigenvalues (``C φ = μ M_V φ`` from ``Re(D* D)``, Thm 6.4),
               the smallest ``D* D`` eigenvalues (:func:`qsa_jax.spectral.dirac_spectrum`,
               ρ = 0), HKS and WKS on the grids of Sun et al. and Aubry et al.
``spin``       :func:`qsa_jax.spin_transform` by a ρ expression in ``x, y, z`` (evaluated on
               the mesh's vertices or face centroids) or by per-mesh ρ files (``rho_dir``).
``fit``        :func:`qsa_jax.fit_curvature_potential` on pairs (source, target).
``aiap``       :func:`qsa_jax.isometric.aiap_spin_transform` with ρ as for ``spin``, or on
               pairs with ρ the half-density difference to the target pose (Eq. 3.6).
``encode``     ``qsa_jax.flow.encode(mesh, solver=...)`` (the shape-space encoding; option
               ``solver``: "exact", or "fixed" for the fit on the flowed sphere, which does
               not stall on real meshes but does not reproduce them exactly); the job raises
               :class:`BatchError` when the installed library has no ``qsa_jax.flow.encode``.

Nothing is lost
---------------
* Every mesh gets a record ``OUT/<name>.<job>.json`` (status, one-line error, seconds, the
  inputs with their sha256, the job options, key numbers) and, when done, its arrays
  ``OUT/<name>.<job>.npz`` (and the output mesh ``OUT/<name>.<job>.obj`` for spin, fit and
  aiap). Files are written atomically (a temporary file beside the target, then
  ``os.replace``), the record last, so a record marked done always has its arrays.
* ``resume=True`` skips every mesh whose record is done with the same job key (the sha256 of
  the job, its options and the inputs' hashes); failed meshes are run again.
* A mesh that raises is recorded failed with its one-line error; the others go on.
* A worker that dies (killed, out of memory) has its task rerun once on another worker
  (``distributed.scheduler.allowed-failures = 1`` on the local cluster; an existing
  scheduler keeps its own setting), then the mesh is recorded failed.
* ``OUT/summary.<job>.parquet`` and ``.csv``: mesh, job, status, seconds, error, inputs and
  the key numbers, one row per mesh.

Worker set-up
-------------
Each worker process sets JAX up once (:class:`WorkerSetup`, a Dask ``WorkerPlugin``, which
also runs on workers that join or restart later): float64, single-threaded XLA
(``--xla_cpu_multi_thread_eigen=false intra_op_parallelism_threads=1``) and ``threads`` BLAS/
OpenMP threads (``OMP/OPENBLAS/MKL_NUM_THREADS``; default 1). The local cluster also passes
these variables to every worker process before it starts. On an existing cluster the
variables are set when the plugin runs, which is too late for a BLAS that the worker loaded
before; start such workers with the same environment (:func:`worker_environment`).

The workers read the input files by path and the client writes the results, so on a cluster
of several machines the inputs must be on a file system every worker sees.
"""

from __future__ import annotations

import dataclasses
import hashlib
import importlib
import json
import logging
import os
import time
from typing import Callable, Sequence

import equinox as eqx
import numpy as np

__all__ = [
    "JOBS",
    "BatchError",
    "BatchRecord",
    "BatchSummary",
    "WorkerSetup",
    "check_batch",
    "collect_inputs",
    "local_cluster",
    "run_batch",
    "worker_environment",
]

_MESH_FORMATS = (".obj", ".off", ".ply", ".stl")

#: job name -> default options (every option a job accepts)
JOBS: dict[str, dict] = {
    "info": {},
    "curvature": {},
    "spectrum": {"k": 20, "dirac_k": 8, "n_times": 16, "n_energies": 16},
    "spin": {"rho_on": "vertex", "normalize": "mean", "placement": "area", "tol": 1e-10,
             "max_steps": 200},
    "fit": {"solver": "newton_cg", "max_steps": 30, "smoothness": 0.0},
    "aiap": {"weight": None, "formulation": "potential", "solver": None, "max_steps": None},
    "encode": {"solver": "exact"},
}
_RHO_JOBS = ("spin", "aiap")


class BatchError(ValueError):
    """A batch cannot start (bad job, option, input, ρ, output folder) or, with
    ``strict=True``, some meshes failed."""


# -- records ------------------------------------------------------------------------------------


class BatchRecord(eqx.Module):
    """The outcome for one mesh (or one source/target pair) of a batch.

    Attributes
    ----------
    mesh : name of the item (the file stem; ``source__target`` for pairs).
    job : the job's name.
    status : ``"done"`` (computed now), ``"skipped"`` (done by an earlier run, ``resume``) or
        ``"failed"``.
    seconds : wall time of the job on its worker (of the earlier run for skipped ones).
    error : the one-line error of a failed item, else ``""``.
    inputs : the input paths; ``hashes`` their sha256 (a per-mesh ρ file included).
    numbers : key numbers of the result (see :data:`JOBS`' job descriptions).
    record : path of the JSON record; ``arrays``: path of the NPZ arrays or ``""``.
    """

    mesh: str
    job: str
    status: str
    seconds: float
    error: str
    inputs: tuple
    hashes: tuple
    numbers: dict
    record: str
    arrays: str


class BatchSummary(eqx.Module):
    """Result of :func:`run_batch`.

    Attributes
    ----------
    records : one :class:`BatchRecord` per item, in input order.
    done, skipped, failed : counts.
    executed : tasks submitted to the cluster in this run (0 when ``resume`` found
        everything done).
    seconds : wall time of the whole batch (cluster start included).
    parquet, csv : paths of the summary table.
    """

    records: tuple
    done: int
    skipped: int
    failed: int
    executed: int
    seconds: float
    parquet: str
    csv: str

    def line(self) -> str:
        """One line: ``N done, N skipped, N failed``."""
        return f"{self.done} done, {self.skipped} skipped, {self.failed} failed"


@dataclasses.dataclass(frozen=True)
class _Task:
    name: str
    job: str
    inputs: tuple  # mesh paths: (mesh,) or (source, target)
    hashes: tuple
    options: dict
    rho: str | None  # expression, or None
    rho_file: str | None
    key: str
    size: int


# -- worker environment -------------------------------------------------------------------------


def worker_environment(threads: int = 1) -> dict[str, str]:
    """Environment variables of a batch worker: single-threaded XLA and ``threads`` BLAS threads.

    Example
    -------
    >>> worker_environment(1)["OMP_NUM_THREADS"]
    '1'
    """
    threads = _positive_int(threads, "threads")
    return {
        "XLA_FLAGS": "--xla_cpu_multi_thread_eigen=false intra_op_parallelism_threads=1",
        "OMP_NUM_THREADS": str(threads),
        "OPENBLAS_NUM_THREADS": str(threads),
        "MKL_NUM_THREADS": str(threads),
    }


try:
    from distributed.diagnostics.plugin import WorkerPlugin as _WorkerPlugin
except ImportError:  # the optional dependency is missing: run_batch says so
    _WorkerPlugin = object


class WorkerSetup(_WorkerPlugin):
    """Dask worker plugin: set the thread environment, import JAX with float64 once.

    Registered by :func:`run_batch` on every worker, including workers that start later
    (a restarted worker after a crash).
    """

    name = "qsa-jax-setup"

    def __init__(self, threads: int = 1):
        self.threads = threads

    def setup(self, worker=None):
        os.environ.update(worker_environment(self.threads))
        import jax

        jax.config.update("jax_enable_x64", True)
        import qsa_jax  # noqa: F401  (float64 and the library's modules, once)
        from .linalg import set_blas_threads

        set_blas_threads(self.threads)


# -- input collection ---------------------------------------------------------------------------


def _positive_int(value, what: str) -> int:
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < 1:
        raise BatchError(f"{what} must be a positive integer, not {value!r}")
    return int(value)


def _sha256(path: str) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def _read_pairs(path: str) -> list[tuple[str, str]]:
    base = os.path.dirname(os.path.abspath(path))
    pairs = []
    with open(path, encoding="utf-8") as f:
        for number, line in enumerate(f, 1):
            line = line.split("#", 1)[0].strip()
            if not line:
                continue
            parts = line.replace(",", " ").split()
            if len(parts) != 2:
                raise BatchError(f"{path}:{number}: expected 'SOURCE TARGET', got {line!r}")
            pairs.append(tuple(os.path.normpath(os.path.join(base, p)) for p in parts))
    if not pairs:
        raise BatchError(f"{path}: no 'SOURCE TARGET' lines")
    return pairs


def collect_inputs(inputs: Sequence, *, pairs: bool = False) -> list[tuple[str, ...]]:
    """The items of a batch: ``(mesh,)`` per mesh file, or ``(source, target)`` pairs.

    Parameters
    ----------
    inputs : mesh files and folders (every ``.obj .off .ply .stl`` file directly inside,
        sorted); with ``pairs=True``: text files of ``SOURCE TARGET`` lines (paths relative
        to the file; ``#`` comments) or ``(source, target)`` tuples.
    pairs : whether the items are source/target pairs (``fit``; ``aiap`` by target pose).

    Raises
    ------
    BatchError : a path that does not exist, a folder without meshes, no items at all.

    Example
    -------
    >>> collect_inputs(["../shared/data/crane_spot.obj"])  # doctest: +SKIP
    [('../shared/data/crane_spot.obj',)]
    """
    if isinstance(inputs, (str, os.PathLike)):
        inputs = [inputs]
    items: list[tuple[str, ...]] = []
    for entry in inputs:
        if isinstance(entry, (tuple, list)):
            if not pairs or len(entry) != 2:
                raise BatchError(f"{entry!r}: a (source, target) pair needs pairs=True")
            items.append(tuple(os.fspath(p) for p in entry))
            continue
        path = os.fspath(entry)
        if not os.path.exists(path):
            raise BatchError(f"{path}: no such file or folder")
        if pairs:
            if os.path.isdir(path):
                raise BatchError(f"{path}: with pairs, give text files of 'SOURCE TARGET' lines")
            items.extend(_read_pairs(path))
        elif os.path.isdir(path):
            found = sorted(os.path.join(path, n) for n in os.listdir(path)
                           if n.lower().endswith(_MESH_FORMATS)
                           and os.path.isfile(os.path.join(path, n)))
            if not found:
                raise BatchError(f"{path}: the folder has no {'/'.join(_MESH_FORMATS)} files")
            items.extend((p,) for p in found)
        else:
            items.append((path,))
    for item in items:
        for p in item:
            if not os.path.isfile(p):
                raise BatchError(f"{p}: no such file")
    if not items:
        raise BatchError("no inputs given")
    return items


def _job_options(job: str, options: dict | None) -> dict:
    if job not in JOBS:
        raise BatchError(f"unknown job {job!r}; use one of {', '.join(JOBS)}")
    options = dict(options or {})
    unknown = sorted(set(options) - set(JOBS[job]))
    if unknown:
        allowed = ", ".join(JOBS[job]) or "none"
        raise BatchError(f"job {job!r} has no option {', '.join(unknown)} (options: {allowed})")
    merged = {**JOBS[job], **options}
    if job == "spectrum":
        for key in merged:
            _positive_int(merged[key], f"spectrum option {key}")
    from .aiap import _SOLVERS  # the solver lists live with the solvers
    from .fit import _SOLVERS as _FIT_SOLVERS
    from .flow import _ENCODE_SOLVERS

    _AIAP_SOLVERS = tuple(dict.fromkeys(s for names in _SOLVERS.values() for s in names))
    choices = {"spin": {"rho_on": ("vertex", "face"), "normalize": ("mean", "project", "none"),
                        "placement": ("area", "unit_radius", "none")},
               "fit": {"solver": _FIT_SOLVERS},
               "aiap": {"formulation": ("potential", "sphere"),
                        "solver": (None,) + _AIAP_SOLVERS},
               "encode": {"solver": _ENCODE_SOLVERS}}.get(job, {})
    for key, allowed in choices.items():
        if merged[key] not in allowed:
            raise BatchError(f"{job} option {key} must be one of {', '.join(map(str, allowed))}, "
                             f"not {merged[key]!r}")
    for key in ("max_steps",):
        if key in merged and merged[key] is not None:
            _positive_int(merged[key], f"{job} option {key}")
    if job == "encode":
        _encode_function()
    return merged


def _encode_function() -> Callable:
    try:
        flow = importlib.import_module("qsa_jax.flow")
    except ImportError:
        flow = None
    encode = getattr(flow, "encode", None)
    if encode is None:
        raise BatchError("job 'encode' is unavailable: this qsa_jax has no qsa_jax.flow.encode "
                         "(the shape-space encoding has not landed); use another job")
    return encode


def _check_expression(expr: str):
    from .cli import evaluate_expression

    try:
        evaluate_expression(expr, np.full((1, 3), 0.5))
    except ValueError as exc:
        if "NaN or infinite" not in str(exc):  # a value at the probe point is not an error
            raise BatchError(f"--rho: {exc}") from None


def _rho_file(rho_dir: str, item: tuple[str, ...]) -> str:
    stem = os.path.splitext(os.path.basename(item[0]))[0]
    for ext in (".txt", ".npy"):
        path = os.path.join(rho_dir, stem + ext)
        if os.path.isfile(path):
            return path
    raise BatchError(f"{rho_dir}: no ρ file {stem}.txt or {stem}.npy for {item[0]}")


def _names(items: list[tuple[str, ...]]) -> list[str]:
    def stem(p):
        return os.path.splitext(os.path.basename(p))[0]

    names = ["__".join(stem(p) for p in item) for item in items]
    seen: dict[str, int] = {}
    for n in names:
        seen[n] = seen.get(n, 0) + 1
    # the same stem in two folders: add a digest of the full paths
    return [n if seen[n] == 1 else
            f"{n}-{hashlib.sha256('|'.join(map(os.path.abspath, item)).encode()).hexdigest()[:8]}"
            for n, item in zip(names, items)]


def check_batch(job: str, inputs: Sequence, *, options: dict | None = None,
                rho: str | None = None, rho_dir=None, pairs: bool = False, out=None,
                workers: int | None = None, scheduler: str | None = None, threads: int = 1
                ) -> tuple[dict, list[tuple[str, ...]]]:
    """Validate a batch before anything runs: the job's options (defaults filled in) and items.

    The arguments are those of :func:`run_batch`; ``out`` is checked only when given.

    Raises
    ------
    BatchError : see :func:`run_batch`.

    Example
    -------
    >>> check_batch("info", ["../shared/data"])[0]  # doctest: +SKIP
    {}
    """
    options = _job_options(job, options)
    if job == "fit" and not pairs:
        raise BatchError("job 'fit' needs source/target pairs (pairs=True, --pairs)")
    if job in _RHO_JOBS and not (job == "aiap" and pairs):
        if (rho is None) == (rho_dir is None):
            raise BatchError(f"job {job!r} needs exactly one of rho (an expression in x, y, z; "
                             "--rho) and rho_dir (a folder of per-mesh ρ files; --rho-dir)")
        if rho is not None:
            _check_expression(rho)
        elif not os.path.isdir(rho_dir):
            raise BatchError(f"{rho_dir}: no such folder (rho_dir)")
    elif rho is not None or rho_dir is not None:
        raise BatchError(f"job {job!r} takes no ρ" + (" (pairs give ρ by target pose)"
                                                       if pairs else ""))
    if pairs and job not in ("fit", "aiap"):
        raise BatchError(f"job {job!r} takes meshes, not pairs")
    _positive_int(threads, "threads")
    if workers is not None:
        if scheduler is not None:
            raise BatchError("give workers (a local cluster) or scheduler (an existing one), "
                             "not both")
        _positive_int(workers, "workers")
    items = collect_inputs(inputs, pairs=pairs)
    rho_files = [_rho_file(rho_dir, item) for item in items] if rho_dir is not None else []
    if out is not None:
        _check_outputs(os.fspath(out), job, items, rho_files)
    return options, items


def _check_outputs(out: str, job: str, items, rho_files):
    """The output folder is a folder that holds no input: results there would be read back
    as inputs next time, and an output could replace an input file."""
    if os.path.exists(out) and not os.path.isdir(out):
        raise BatchError(f"{out}: exists and is not a folder; choose another --out")
    inputs = {os.path.realpath(p) for item in items for p in item} | set(
        map(os.path.realpath, rho_files))
    if os.path.realpath(out) in {os.path.dirname(p) for p in inputs}:
        raise BatchError(f"{out}: the output folder holds input files; choose another --out")
    for name in _names(items):
        for path in _paths(out, name, job):
            if os.path.realpath(path) in inputs:
                raise BatchError(f"{path}: an output would replace an input file")


def _plan(job, inputs, options, rho, rho_dir, pairs, **checks) -> list[_Task]:
    options, items = check_batch(job, inputs, options=options, rho=rho, rho_dir=rho_dir,
                                 pairs=pairs, **checks)
    tasks = []
    for name, item in zip(_names(items), items):
        rho_file = _rho_file(rho_dir, item) if rho_dir is not None else None
        hashes = tuple(_sha256(p) for p in item + ((rho_file,) if rho_file else ()))
        key = hashlib.sha256(json.dumps(
            {"job": job, "options": options, "rho": rho, "hashes": hashes},
            sort_keys=True, default=str).encode()).hexdigest()
        tasks.append(_Task(name, job, item, hashes, options, rho, rho_file, key,
                           sum(os.path.getsize(p) for p in item)))
    return tasks


# -- the jobs (run on the workers) --------------------------------------------------------------


def _load(path):
    import warnings

    from .mesh import MeshWarning, load_mesh

    with warnings.catch_warnings():
        warnings.simplefilter("ignore", MeshWarning)
        return load_mesh(path)


def _task_rho(task: _Task, mesh, rho_on: str = "vertex") -> np.ndarray:
    if task.rho_file is not None:
        if task.rho_file.endswith(".npy"):
            return np.asarray(np.load(task.rho_file), dtype=np.float64).ravel()
        return np.loadtxt(task.rho_file, dtype=np.float64, ndmin=1)
    from .cli import evaluate_expression

    points = np.asarray(mesh.vertices)
    if rho_on == "face":
        points = points[mesh.faces].mean(axis=1)
    return evaluate_expression(task.rho, points)


def _job_info(task, o):
    from .mesh import mesh_info

    info = mesh_info(_load(task.inputs[0]))
    numbers = {"V": info.n_vertices, "F": info.n_faces, "E": info.n_edges,
               "boundary_loops": len(info.boundary_loops), "components": info.n_components,
               "euler": info.euler_characteristic, "genus": info.genus, "area": info.area,
               "volume": info.volume, "orientation": info.orientation,
               "unreferenced": info.n_unreferenced}
    return {}, numbers, None


def _job_curvature(task, o):
    from .geometry import mean_curvature, mean_curvature_half_density

    mesh = _load(task.inputs[0])
    H = np.asarray(mean_curvature(mesh))
    half = np.asarray(mean_curvature_half_density(mesh))
    return ({"mean_curvature": H, "half_density": half},
            {"V": mesh.n_vertices, "H_min": float(H.min()), "H_max": float(H.max()),
             "H_mean": float(H.mean())}, None)


def spectrum_grids(mu: np.ndarray, n_times: int, n_energies: int):
    """HKS times and WKS energies for eigenvalues ``mu`` (ascending, ``mu[0]`` ≈ 0).

    Times: ``n_times`` log-spaced in ``[4 ln 10 / μ_max, 4 ln 10 / μ_1]`` (Sun et al. 2009).
    Energies: ``n_energies`` uniform in ``[log μ_1, log μ_max]``, width σ = 7 × spacing (Aubry
    et al. 2011). ``μ_1`` is the first eigenvalue above ``1e-10 μ_max``.

    Example
    -------
    >>> t, e, s = spectrum_grids(np.array([0.0, 2.0, 6.0]), 3, 3)
    >>> bool(np.isclose(t[0], 4 * np.log(10) / 6.0)), bool(np.isclose(e[-1], np.log(6.0)))
    (True, True)
    """
    mu = np.asarray(mu, dtype=np.float64)
    positive = mu[mu > 1e-10 * mu.max()]
    if positive.size == 0:
        raise ValueError("no positive Laplace–Beltrami eigenvalue: ask for a larger k")
    lo, hi = positive[0], mu[-1]
    times = np.geomspace(4 * np.log(10) / hi, 4 * np.log(10) / lo, n_times)
    energies = np.linspace(np.log(lo), np.log(hi), n_energies)
    spacing = energies[1] - energies[0] if n_energies > 1 else np.log(hi / lo) or 1.0
    return times, energies, 7.0 * spacing


def _job_spectrum(task, o):
    from .spectral import (
        dirac_spectrum,
        heat_kernel_signature,
        laplace_beltrami_eigenpairs,
        wave_kernel_signature,
    )

    mesh = _load(task.inputs[0])
    k = min(o["k"], mesh.n_vertices)
    mu, phi = laplace_beltrami_eigenpairs(mesh, k)
    dirac = dirac_spectrum(mesh, min(o["dirac_k"], mesh.n_vertices))
    times, energies, sigma = spectrum_grids(mu, o["n_times"], o["n_energies"])
    arrays = {"lb_eigenvalues": mu, "dirac_eigenvalues": dirac.eigenvalues,
              "dirac_multiplicity": dirac.multiplicity, "dirac_residual": dirac.residual,
              "hks_times": times, "hks": heat_kernel_signature(mu, phi, times),
              "wks_energies": energies, "wks_sigma": np.float64(sigma),
              "wks": wave_kernel_signature(mu, phi, energies, sigma)}
    positive = mu[mu > 1e-10 * mu.max()]
    return arrays, {"V": mesh.n_vertices, "lb_1": float(positive[0]), "lb_max": float(mu[-1]),
                    "dirac_0": float(dirac.eigenvalues[0]),
                    "dirac_max": float(dirac.eigenvalues[-1]),
                    "dirac_residual": float(dirac.residual.max())}, None


def _job_spin(task, o):
    from .spin import spin_transform

    mesh = _load(task.inputs[0])
    rho = _task_rho(task, mesh, o["rho_on"])
    out = spin_transform(mesh, rho, rho_on=o["rho_on"], normalize=o["normalize"],
                         placement=o["placement"], tol=o["tol"], max_steps=o["max_steps"],
                         warm_start=False)
    return ({"vertices": np.asarray(out.vertices), "lam": np.asarray(out.lam),
             "rho": np.asarray(out.rho)},
            {"V": mesh.n_vertices, "eigenvalue": float(out.eigenvalue),
             "residual": float(out.residual), "steps": int(out.steps),
             "poisson_residual": float(out.poisson_residual)}, out.mesh)


def _job_fit(task, o):
    from .fit import fit_curvature_potential

    source, target = (_load(p) for p in task.inputs)
    fit = fit_curvature_potential(source, target, solver=o["solver"], max_steps=o["max_steps"],
                                  smoothness=o["smoothness"])
    return ({"rho": np.asarray(fit.rho), "vertices": np.asarray(fit.vertices)},
            {"V": source.n_vertices, "loss": float(fit.loss), "distance": float(fit.distance),
             "steps": int(fit.steps), "converged": bool(fit.converged), "solver": fit.solver,
             "start": fit.start},
            source.with_vertices(fit.vertices))


def _job_aiap(task, o):
    from .fit import half_density_potential
    from .aiap import aiap_spin_transform

    source = _load(task.inputs[0])
    if len(task.inputs) == 2:
        target = _load(task.inputs[1])
        if target.topology != source.topology:
            raise ValueError(f"{task.inputs[1]} does not have the faces of {task.inputs[0]}")
        rho = half_density_potential(source, target)
    else:
        rho = _task_rho(task, source)
    out = aiap_spin_transform(source, rho, weight=o["weight"], formulation=o["formulation"],
                              solver=o["solver"], max_steps=o["max_steps"])
    m = out.metrics
    return ({"vertices": np.asarray(out.vertices), "lam": np.asarray(out.lam),
             "rho": np.asarray(out.rho)},
            {"V": source.n_vertices, "edge_mean": float(m["edge_mean"]),
             "area_mean": float(m["area_mean"]), "rho_misfit": float(m["rho_misfit"]),
             "steps": int(out.steps), "converged": bool(out.converged)}, out.mesh)


def _fields(result) -> dict:
    if isinstance(result, dict):
        return dict(result)
    if dataclasses.is_dataclass(result):
        return {f.name: getattr(result, f.name) for f in dataclasses.fields(result)}
    return dict(vars(result))


def _job_encode(task, o):
    mesh = _load(task.inputs[0])
    arrays, numbers = {}, {"V": mesh.n_vertices}
    for name, value in _fields(_encode_function()(mesh, solver=o["solver"])).items():
        if isinstance(value, (bool, int, float, str, np.generic)) or np.ndim(value) == 0:
            try:
                numbers[name] = value if isinstance(value, (bool, str)) else float(value)
            except (TypeError, ValueError):
                continue
        else:
            try:
                arrays[name] = np.asarray(value)
            except (TypeError, ValueError):
                continue
    return arrays, numbers, None


_RUNNERS = {"info": _job_info, "curvature": _job_curvature, "spectrum": _job_spectrum,
            "spin": _job_spin, "fit": _job_fit, "aiap": _job_aiap, "encode": _job_encode}


def _first_line(exc: BaseException) -> str:
    text = str(exc).strip().splitlines()
    return f"{type(exc).__name__}: {text[0] if text else ''}".rstrip(": ")


def _run_task(task: _Task) -> dict:
    """Run one item on a worker; every exception becomes a failed outcome (one line)."""
    start = time.perf_counter()
    try:
        arrays, numbers, mesh = _RUNNERS[task.job](task, task.options)
        bad = [k for k, v in arrays.items()
               if np.issubdtype(np.asarray(v).dtype, np.floating) and not np.isfinite(v).all()]
        if bad:
            from .linalg import HealthError

            raise HealthError(f"non-finite values in {', '.join(bad)}: check the mesh and the "
                              "job's options")
        out = {"status": "done", "error": "", "arrays": arrays, "numbers": numbers,
               "mesh": None if mesh is None else (np.asarray(mesh.vertices), mesh.faces)}
    except Exception as exc:  # recorded, so that one bad mesh does not stop the batch
        out = {"status": "failed", "error": _first_line(exc), "arrays": {}, "numbers": {},
               "mesh": None}
    out["seconds"] = time.perf_counter() - start
    out["pid"] = os.getpid()
    return out


# -- output files (written by the client) -------------------------------------------------------


def _atomic(path: str, write: Callable[[str], None]):
    from ._io import atomic_path

    with atomic_path(path) as tmp:
        write(tmp)


def _write_json(path: str, data: dict):
    def write(tmp):
        with open(tmp, "w", encoding="utf-8") as f:
            json.dump(data, f, indent=1, sort_keys=True, default=_json_default)
            f.flush()
            os.fsync(f.fileno())

    _atomic(path, write)


def _json_default(value):
    if isinstance(value, np.generic):
        return value.item()
    raise TypeError(f"cannot store {type(value).__name__} in a record")


def _paths(out: str, name: str, job: str) -> tuple[str, str, str]:
    stem = os.path.join(out, f"{name}.{job}")
    return stem + ".json", stem + ".npz", stem + ".obj"


def _save(out: str, task: _Task, outcome: dict) -> BatchRecord:
    record_path, npz_path, mesh_path = _paths(out, task.name, task.job)
    arrays_path = ""
    if outcome["status"] == "done":
        if outcome["arrays"]:
            _atomic(npz_path, lambda tmp: np.savez(tmp, **outcome["arrays"]))
            arrays_path = npz_path
        if outcome["mesh"] is not None:
            from .mesh import Mesh, save_mesh

            vertices, faces = outcome["mesh"]
            _atomic(mesh_path, lambda tmp: save_mesh(tmp, Mesh(vertices, faces, validate=False),
                                                     overwrite=True))
    data = {"mesh": task.name, "job": task.job, "status": outcome["status"],
            "error": outcome["error"], "seconds": outcome["seconds"], "key": task.key,
            "inputs": [{"path": os.path.abspath(p), "sha256": h}
                       for p, h in zip(task.inputs + ((task.rho_file,) if task.rho_file else ()),
                                       task.hashes)],
            "options": task.options, "rho": task.rho, "numbers": outcome["numbers"],
            "arrays": os.path.basename(arrays_path),
            "mesh_file": os.path.basename(mesh_path) if outcome["mesh"] is not None else "",
            "finished": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())}
    _write_json(record_path, data)
    return _record(task, data, outcome["status"], record_path)


def _record(task, data, status, record_path) -> BatchRecord:
    arrays = os.path.join(os.path.dirname(record_path), data["arrays"]) if data["arrays"] else ""
    return BatchRecord(mesh=task.name, job=task.job, status=status,
                       seconds=float(data["seconds"]), error=data["error"], inputs=task.inputs,
                       hashes=task.hashes, numbers=dict(data["numbers"]), record=record_path,
                       arrays=arrays)


def _previous(out: str, task: _Task) -> BatchRecord | None:
    record_path, _, _ = _paths(out, task.name, task.job)
    try:
        with open(record_path, encoding="utf-8") as f:
            data = json.load(f)
    except (OSError, ValueError):
        return None
    if data.get("status") != "done" or data.get("key") != task.key:
        return None
    for name in (data.get("arrays"), data.get("mesh_file")):
        if name and not os.path.isfile(os.path.join(out, name)):
            return None
    return _record(task, data, "skipped", record_path)


def _write_summary(out: str, job: str, records: list[BatchRecord]) -> tuple[str, str]:
    import pyarrow as pa
    import pyarrow.csv as pacsv
    import pyarrow.parquet as pq

    keys: list[str] = []
    for r in records:
        keys += [k for k in r.numbers if k not in keys]
    rows = [{"mesh": r.mesh, "job": r.job, "status": r.status, "seconds": r.seconds,
             "error": r.error, "inputs": ";".join(r.inputs),
             **{k: r.numbers.get(k) for k in keys}} for r in records]
    columns = {name: [row[name] for row in rows] for name in rows[0]}
    table = pa.table({name: _column(values) for name, values in columns.items()})
    parquet = os.path.join(out, f"summary.{job}.parquet")
    csv = os.path.join(out, f"summary.{job}.csv")
    _atomic(parquet, lambda tmp: pq.write_table(table, tmp))
    _atomic(csv, lambda tmp: pacsv.write_csv(table, tmp))
    return parquet, csv


def _column(values):
    import pyarrow as pa

    present = [v for v in values if v is not None]
    if present and all(isinstance(v, bool) for v in present):
        return pa.array(values, type=pa.bool_())
    if present and all(isinstance(v, (int, float, np.number)) and not isinstance(v, bool)
                       for v in present):
        kind = pa.int64() if all(isinstance(v, (int, np.integer)) for v in present) else pa.float64()
        return pa.array(values, type=kind)
    return pa.array([None if v is None else str(v) for v in values], type=pa.string())


# -- the cluster --------------------------------------------------------------------------------


#: how long a local cluster waits for a dead worker's nanny to bring it back before giving up
#: on it (Dask's default, 15 s, is shorter than a restart on a loaded machine)
_LOST_WORKER_TIMEOUT = "300s"


def _batch_cluster_class():
    from distributed import LocalCluster

    class _BatchCluster(LocalCluster):
        def _update_worker_status(self, op, msg):
            import dask

            # the timeout is read here, when a worker is lost, not when the cluster starts
            with dask.config.set({"distributed.deploy.lost-worker-timeout":
                                  _LOST_WORKER_TIMEOUT}):
                super()._update_worker_status(op, msg)

    return _BatchCluster


def local_cluster(workers: int = 2, *, threads: int = 1, memory_limit="auto"):
    """A local Dask cluster of ``workers`` single-threaded worker processes for batches.

    Every worker process starts with :func:`worker_environment` (XLA and BLAS thread limits)
    and is restarted by its nanny if it dies; a task whose worker died is rerun once
    (``allowed_failures=1``), then reported as ``KilledWorker``. A worker is sent one task at
    a time (``worker-saturation = 1``), so a worker's death affects only the mesh it runs. A
    restart may take up to 300 s (Dask gives up on a lost worker after 15 s by default, less
    than a restart takes on a loaded machine).

    Example
    -------
    >>> with local_cluster(2) as cluster:  # doctest: +SKIP
    ...     summary = run_batch("info", ["meshes/"], "out", scheduler=cluster.scheduler_address)
    """
    import dask

    _BatchCluster = _batch_cluster_class()
    workers = _positive_int(workers, "workers")
    env = worker_environment(threads)
    blas = {k: v for k, v in env.items() if k != "XLA_FLAGS"}
    spawn = {**dask.config.get("distributed.nanny.pre-spawn-environ", {}), **blas}
    # the BLAS variables must be in the environment before the worker process starts;
    # saturation 1: a worker holds only the task it runs (the rest wait on the scheduler), so
    # a dying worker takes no queued mesh with it
    with dask.config.set({"distributed.nanny.pre-spawn-environ": spawn,
                          "distributed.scheduler.allowed-failures": 1,
                          "distributed.scheduler.worker-saturation": 1.0}):
        return _BatchCluster(n_workers=workers, threads_per_worker=1, processes=True,
                             memory_limit=memory_limit, env=env, dashboard_address=None,
                             silence_logs=logging.ERROR,
                             scheduler_kwargs={"allowed_failures": 1, "dashboard_address": ":0"})


def _require_dask():
    try:
        import distributed  # noqa: F401
        import pyarrow  # noqa: F401
    except ImportError as exc:
        raise BatchError(f"batches need dask.distributed and pyarrow ({exc}); install "
                         "qsa_jax[batch]") from None


def run_batch(
    job: str,
    inputs: Sequence,
    out: str | os.PathLike,
    *,
    options: dict | None = None,
    rho: str | None = None,
    rho_dir: str | os.PathLike | None = None,
    pairs: bool = False,
    workers: int | None = None,
    scheduler: str | None = None,
    threads: int = 1,
    resume: bool = False,
    strict: bool = False,
    progress: Callable[[str], None] | None = None,
) -> BatchSummary:
    """Run ``job`` over a collection of meshes, one Dask task per mesh; see the module docstring.

    Parameters
    ----------
    job : one of :data:`JOBS` (``info curvature spectrum spin fit aiap encode``).
    inputs : mesh files and folders, or with ``pairs`` files of ``SOURCE TARGET`` lines /
        ``(source, target)`` tuples (:func:`collect_inputs`).
    out : output folder (created; it must not be a file or a folder that holds inputs).
    options : job options, defaults in :data:`JOBS` (``spectrum``: ``k`` Laplace–Beltrami
        eigenpairs, ``dirac_k`` Dirac eigenvalues, ``n_times``/``n_energies`` HKS/WKS samples;
        ``spin``: ``rho_on normalize placement tol max_steps``; ``fit``: ``solver max_steps
        smoothness``; ``aiap``: ``weight method max_steps``).
    rho : ``spin``/``aiap``: an expression in ``x, y, z`` (:func:`qsa_jax.cli.evaluate_expression`),
        evaluated at the vertices (or face centroids for ``rho_on="face"``); or
    rho_dir : a folder with one ρ file per mesh, ``<stem>.txt`` (one value per line) or
        ``<stem>.npy``.
    pairs : the items are source/target pairs (``fit``; ``aiap`` with ρ by target pose, Eq. 3.6).
    workers : worker processes of the local cluster (default: CPU count, at most the number
        of items to run); not with ``scheduler``.
    scheduler : address of an existing Dask scheduler (``tcp://host:8786``) instead.
    threads : BLAS/OpenMP threads per worker (default 1).
    resume : skip items already done with the same inputs and options.
    strict : raise :class:`BatchError` after writing everything if an item failed.
    progress : callable taking one message string, called once per item as it finishes or is
        skipped (``"name: done (1.2 s)"``, ``"name: failed: MeshError: ..."``).

    Returns
    -------
    BatchSummary

    Raises
    ------
    BatchError : bad job, option, input or ρ, an output folder that is a file, ``encode``
        without ``qsa_jax.flow.encode``, missing Dask/pyarrow; with ``strict``, failures.

    Example
    -------
    >>> s = run_batch("spectrum", ["../shared/data"], "out", workers=2)  # doctest: +SKIP
    >>> s.line()  # doctest: +SKIP
    '12 done, 0 skipped, 0 failed'
    """
    start = time.perf_counter()
    _require_dask()
    rho_dir = None if rho_dir is None else os.fspath(rho_dir)
    out = os.fspath(out)
    tasks = _plan(job, inputs, options, rho, rho_dir, pairs, out=out, workers=workers,
                  scheduler=scheduler, threads=threads)
    os.makedirs(out, exist_ok=True)
    say = progress or (lambda message: None)

    records: dict[str, BatchRecord] = {}
    todo = []
    for task in tasks:
        previous = _previous(out, task) if resume else None
        if previous is not None:
            records[task.name] = previous
            say(f"{task.name}: skipped (done earlier)")
        else:
            todo.append(task)
    if todo:
        for task, outcome in _execute(todo, workers, scheduler, threads):
            record = _save(out, task, outcome)
            records[task.name] = record
            say(f"{task.name}: {record.status}" + (f": {record.error}" if record.error
                                                   else f" ({record.seconds:.1f} s)"))
    ordered = [records[t.name] for t in tasks]
    parquet, csv = _write_summary(out, job, ordered)
    count = {s: sum(r.status == s for r in ordered) for s in ("done", "skipped", "failed")}
    summary = BatchSummary(records=tuple(ordered), done=count["done"],
                           skipped=count["skipped"], failed=count["failed"],
                           executed=len(todo), seconds=time.perf_counter() - start,
                           parquet=parquet, csv=csv)
    if strict and summary.failed:
        raise BatchError(f"{summary.failed} of {len(ordered)} items failed; see {csv}")
    return summary


def _execute(tasks: list[_Task], workers, scheduler, threads):
    """Yield ``(task, outcome)`` as the cluster finishes them."""
    from distributed import Client, as_completed

    cluster = None
    if scheduler is None:
        n = workers or os.cpu_count() or 1
        cluster = local_cluster(min(n, len(tasks)), threads=threads)
    try:
        with Client(cluster if cluster is not None else scheduler, set_as_default=False) as client:
            client.register_plugin(WorkerSetup(threads))
            futures, submitted = {}, {}
            for task in tasks:
                future = client.submit(_run_task, task, key=f"qsa-{task.name}-{task.key[:16]}",
                                       retries=1, pure=False, priority=task.size)
                futures[future] = task
                submitted[task.name] = time.perf_counter()
            for future in as_completed(list(futures), loop=client.loop):
                task = futures[future]
                try:
                    outcome = future.result()
                except Exception as exc:  # KilledWorker: its worker died twice
                    outcome = {"status": "failed", "error": _worker_error(exc), "arrays": {},
                               "numbers": {}, "mesh": None,
                               "seconds": time.perf_counter() - submitted[task.name],
                               "pid": None}
                future.release()
                yield task, outcome
    finally:
        if cluster is not None:
            cluster.close()


def _worker_error(exc: BaseException) -> str:
    from distributed import KilledWorker

    if isinstance(exc, KilledWorker):
        return ("KilledWorker: the worker running this mesh died (killed or out of memory) "
                "on every try")
    return _first_line(exc)
