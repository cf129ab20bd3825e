"""Shared fixtures and helpers for the qsa_jax test-suite.

* ``data_path`` / ``load_shared`` (and the ``data_dir`` fixture): the real meshes in
  ``../shared/data`` (relative to the repository root). Tests that need them are skipped with a
  clear reason when the folder or a file is absent. Loaded meshes are cached for the whole
  session (loading and topology building is the slow part). ``readme_table`` parses the
  folder's README summary table.
* Small generated meshes: (perturbed) icospheres and ellipsoids obtained by scaling an icosphere.
* ``reference``: ``benchmarks/_reference.py``, the independent NumPy/SciPy assembly.
* ``to_scipy``: BCOO → SciPy CSR conversion.
"""

from __future__ import annotations

import functools
import importlib.util
import os
import re
import warnings
from pathlib import Path

import numpy as np
import pytest
import scipy.sparse as sp

import qsa_jax  # noqa: F401  (enables float64)

REPO_ROOT = Path(__file__).resolve().parents[1]
#: ../shared/data relative to the repository root (QSA_SHARED_DATA overrides it, e.g. to test skipping)
DATA_DIR = Path(os.environ.get("QSA_SHARED_DATA", REPO_ROOT.parent / "shared" / "data"))

#: closed meshes of ../shared/data (bob is closed but genus 1)
CLOSED_MESHES = [
    "tosca_wolf0.off",
    "tosca_wolf1.off",
    "tosca_wolf2.off",
    "crane_spot.obj",
    "crane_blub.obj",
    "stanford_bunny_closed.off",
    "stanford_armadillo.obj",
    "cyberware_igea.ply",
    "crane_bob.obj",
]
#: meshes with boundary (bunny_open is loaded with its unreferenced vertices dropped)
OPEN_MESHES = ["tosca_cat0.off", "stanford_bunny_open.obj"]


def data_path(name: str) -> Path:
    """Path of a shared mesh, or skip the calling test with the reason."""
    if not DATA_DIR.is_dir():
        pytest.skip(f"../shared/data not found: {DATA_DIR} does not exist")
    path = DATA_DIR / name
    if not path.is_file():
        pytest.skip(f"../shared/data not found: {path} is missing")
    return path


@functools.lru_cache(maxsize=None)
def _load_cached(name: str, drop: bool):
    from qsa_jax.mesh import MeshWarning, load_mesh

    with warnings.catch_warnings():
        warnings.simplefilter("ignore", MeshWarning)
        return load_mesh(DATA_DIR / name, drop_unreferenced_vertices=drop)


def load_shared(name: str, drop_unreferenced: bool | None = None):
    """A shared mesh as a qsa_jax Mesh (cached). ``stanford_bunny_open`` drops unused vertices."""
    data_path(name)
    if drop_unreferenced is None:
        drop_unreferenced = name == "stanford_bunny_open.obj"
    return _load_cached(name, bool(drop_unreferenced))


@functools.lru_cache(maxsize=1)
def readme_table() -> dict[str, dict[str, int | str]]:
    """The summary table of ../shared/data/README.md, parsed: file → {V, F, chi, genus, loops, ...}."""
    text = data_path("README.md").read_text(encoding="utf-8")
    lines = [l for l in text.splitlines() if l.startswith("|")]
    header = None
    table = {}
    for line in lines:
        cells = [c.strip() for c in line.strip().strip("|").split("|")]
        if cells[0] == "file" and "V" in cells:
            header = cells
            continue
        if header is None or set(cells[0]) <= set("-: "):
            continue
        if len(cells) != len(header) or not cells[0].endswith((".off", ".obj", ".ply")):
            if header is not None and table:
                break
            continue

        def num(s):
            return int(re.sub(r"[*\s]", "", s).replace("−", "-"))

        row = dict(zip(header, cells))
        table[cells[0]] = {
            "V": num(row["V"]),
            "F": num(row["F"]),
            "watertight": row["watertight"] == "yes",
            "chi": num(row["χ (euler)"]),
            "genus": num(row["genus"]),
            "loops": num(row["boundary loops"]),
            "components": num(row["components"]),
            "orient": row["orient"],
        }
    if not table:
        pytest.skip("../shared/data/README.md has no parsable summary table")
    return table


# -- generated meshes ---------------------------------------------------------------------------


def icosphere(subdivisions: int = 2, radius: float = 1.0, perturb: float = 0.0, seed: int = 0):
    """(vertices, faces) of a trimesh icosphere, optionally with radial noise of relative size ``perturb``."""
    import trimesh

    s = trimesh.creation.icosphere(subdivisions)
    v = np.asarray(s.vertices, dtype=np.float64) * radius
    if perturb:
        rng = np.random.default_rng(seed)
        v = v * (1.0 + perturb * rng.uniform(-1.0, 1.0, size=(len(v), 1)))
    return v, np.asarray(s.faces, dtype=np.int64)


def ellipsoid(subdivisions: int, axes=(1.0, 1.5, 2.5)):
    """(vertices, faces) of an icosphere scaled by ``axes``; the vertices lie on the ellipsoid."""
    v, f = icosphere(subdivisions)
    return v * np.asarray(axes, dtype=np.float64), f


def bumpy_mesh(subdivisions: int = 2, amplitude: float = 0.25):
    """The bumpy sphere of the flow and encoding tests: an icosphere with r = 1 + a sin(3x) y."""
    from qsa_jax import Mesh

    v, f = icosphere(subdivisions)
    return Mesh(v * (1.0 + amplitude * np.sin(3 * v[:, 0]) * v[:, 1])[:, None], f)


def random_rigid_motion(seed: int = 0, scale: float = 1.0):
    """(R, t): a random proper rotation (scipy) and a translation of size ~``scale``."""
    from scipy.spatial.transform import Rotation

    rng = np.random.default_rng(seed)
    R = Rotation.random(random_state=seed).as_matrix()
    t = scale * rng.standard_normal(3)
    return R, t


def sphere_with_rho(level: int, perturb: float, seed: int, amplitude: float, field_seed: int):
    """A perturbed icosphere as a Mesh and a smooth, mean-free ρ of the given amplitude."""
    from qsa_jax import Mesh
    from qsa_jax.spin import normalize_rho

    v, f = icosphere(level, perturb=perturb, seed=seed)
    mesh = Mesh(v, f)
    return mesh, np.asarray(normalize_rho(mesh, amplitude * smooth_field(v, field_seed)))


def similarity_residual(x, y, w):
    """``(s R x + t − y, y − ȳ)`` for the similarity that best maps x onto y with weights w
    (weighted Umeyama, NumPy; ȳ the weighted centroid)."""
    w = w / w.sum()
    mx, my = w @ x, w @ y
    xc, yc = x - mx, y - my
    u, s, vt = np.linalg.svd((w[:, None] * yc).T @ xc)
    d = np.diag([1.0, 1.0, np.sign(np.linalg.det(u @ vt))])
    scale = np.trace(np.diag(s) @ d) / np.sum(w * np.sum(xc**2, 1))
    return scale * xc @ (u @ d @ vt).T + my - y, yc


def dense(E) -> np.ndarray:
    """A BCOO or SciPy matrix as a dense NumPy array."""
    return np.asarray(E.todense())


def smooth_field(points: np.ndarray, seed: int = 0) -> np.ndarray:
    """A random smooth scalar field (sums of sines) evaluated at ``points``, of size O(1)."""
    rng = np.random.default_rng(seed)
    points = np.asarray(points, dtype=np.float64)
    size = np.ptp(points, axis=0).max()
    centred = (points - points.mean(0)) / size
    out = np.zeros(len(points))
    for _ in range(3):
        k = rng.normal(size=3) * 4.0
        out += rng.uniform(0.5, 1.5) * np.sin(centred @ k + rng.uniform(0, 2 * np.pi))
    return out


def rel_max_err(a, b) -> float:
    """max|a − b| / max|b| for dense arrays or SciPy sparse matrices."""
    if sp.issparse(a) or sp.issparse(b):
        diff = sp.csr_matrix(a) - sp.csr_matrix(b)
        num = abs(diff).max() if diff.nnz else 0.0
        den = abs(sp.csr_matrix(b)).max()
        return float(num / den)
    a, b = np.asarray(a), np.asarray(b)
    return float(np.max(np.abs(a - b)) / np.max(np.abs(b)))


def to_scipy(M) -> sp.csr_matrix:
    """A jax BCOO matrix as a SciPy CSR matrix (duplicates summed)."""
    idx = np.asarray(M.indices)
    return sp.coo_matrix((np.asarray(M.data), (idx[:, 0], idx[:, 1])), shape=M.shape).tocsr()


@functools.lru_cache(maxsize=1)
def _reference_module():
    path = REPO_ROOT / "benchmarks" / "_reference.py"
    spec = importlib.util.spec_from_file_location("qsa_reference", path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def pytest_configure(config):
    # gpytoolbox imports deprecated NumPy/SciPy namespaces; not our concern
    config.addinivalue_line("filterwarnings", "ignore::DeprecationWarning:gpytoolbox.*")


# -- fixtures -----------------------------------------------------------------------------------


@pytest.fixture(scope="session")
def data_dir() -> Path:
    if not DATA_DIR.is_dir():
        pytest.skip(f"../shared/data not found: {DATA_DIR} does not exist")
    return DATA_DIR


@pytest.fixture(scope="session")
def reference():
    """benchmarks/_reference.py (NumPy/SciPy only, independent of qsa_jax)."""
    return _reference_module()
