"""qsa_jax.batch on a real local Dask cluster of 2 worker processes (no mocks).

One cluster is shared by the module (starting worker processes and compiling in them is the
slow part). Every numeric result is compared with the serial library call in this process;
the fault tests kill real worker processes with SIGKILL.
"""

from __future__ import annotations

import hashlib
import json
import os
import signal
import threading
import time

import numpy as np
import pytest

pytest.importorskip("distributed")
pytest.importorskip("pyarrow")

from qsa_jax import batch  # noqa: E402
from qsa_jax.cli import evaluate_expression, main  # noqa: E402
from qsa_jax.mesh import Mesh, load_mesh, save_mesh  # noqa: E402

from conftest import icosphere  # noqa: E402

RHO = "2*sin(3*x)*cos(2*y)"


@pytest.fixture(scope="module")
def cluster():
    from distributed import Client

    cl = batch.local_cluster(2)
    client = Client(cl, set_as_default=False)
    yield cl, client
    client.close()
    cl.close()


def _write_spheres(folder, count, subdivisions=2, corrupt=False):
    os.makedirs(folder, exist_ok=True)
    for i in range(count):
        v, f = icosphere(subdivisions, radius=1.0 + 0.2 * i, perturb=0.05, seed=i)
        save_mesh(os.path.join(folder, f"sphere{i}.off"), Mesh(v, f), overwrite=True)
    if corrupt:
        with open(os.path.join(folder, "corrupt.off"), "w") as fh:
            fh.write("OFF\n4 2 0\n0 0 0\n1 0 0\n0 1 0\n")  # truncated: 3 of 4 vertices, no faces
    return folder


def _sha(path):
    return hashlib.sha256(open(path, "rb").read()).hexdigest()


def _rel(a, b):
    return float(np.max(np.abs(np.asarray(a) - np.asarray(b))) / np.max(np.abs(b)))


def test_worker_setup(cluster):
    """Every worker has float64 JAX, single-threaded XLA and 1 BLAS thread from its start."""
    cl, client = cluster
    client.register_plugin(batch.WorkerSetup(1))

    def probe():
        import jax

        start_env = dict(kv.split("=", 1) for kv in
                         open("/proc/self/environ").read().split("\0") if "=" in kv)
        return (bool(jax.config.jax_enable_x64), os.environ.get("XLA_FLAGS"),
                {k: start_env.get(k) for k in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS",
                                               "MKL_NUM_THREADS")})

    results = client.run(probe)
    assert len(results) == 2
    want = batch.worker_environment(1)
    for x64, xla, env in results.values():
        assert x64 is True
        assert xla == want["XLA_FLAGS"]
        assert env == {k: "1" for k in env}  # set before the process started


def test_spectrum_matches_serial_and_corrupt_mesh_recorded(cluster, tmp_path):
    from qsa_jax.spectral import (
        dirac_spectrum,
        heat_kernel_signature,
        laplace_beltrami_eigenpairs,
        wave_kernel_signature,
    )

    cl, _ = cluster
    folder = _write_spheres(tmp_path / "in", 2, corrupt=True)
    out = tmp_path / "out"
    messages = []
    s = batch.run_batch("spectrum", [folder], out, scheduler=cl.scheduler_address,
                        options={"k": 12, "dirac_k": 5}, progress=messages.append)
    assert (s.done, s.skipped, s.failed, s.executed) == (2, 0, 1, 3)
    assert len(messages) == 3
    by_name = {r.mesh: r for r in s.records}
    bad = by_name["corrupt"]
    assert bad.status == "failed" and bad.error.startswith("MeshError:")
    assert "\n" not in bad.error
    for i in range(2):
        r = by_name[f"sphere{i}"]
        path = folder / f"sphere{i}.off"
        assert r.status == "done" and r.hashes == (_sha(path),)
        mesh = load_mesh(path)
        mu, phi = laplace_beltrami_eigenpairs(mesh, 12)
        gamma = dirac_spectrum(mesh, 5).eigenvalues
        data = np.load(r.arrays)
        assert _rel(data["lb_eigenvalues"], mu) < 1e-9
        assert np.max(np.abs(data["dirac_eigenvalues"] - gamma)) < 1e-9 * np.max(gamma)
        hks = heat_kernel_signature(mu, phi, data["hks_times"])
        wks = wave_kernel_signature(mu, phi, data["wks_energies"], float(data["wks_sigma"]))
        assert _rel(data["hks"], hks) < 1e-8 and _rel(data["wks"], wks) < 1e-8
        # Sun et al.'s time range, from the serial eigenvalues
        assert np.isclose(data["hks_times"][0], 4 * np.log(10) / mu[-1], rtol=1e-9)
        assert np.isclose(r.numbers["lb_1"], mu[1], rtol=1e-9)
        rec = json.load(open(r.record))
        assert rec["inputs"][0]["sha256"] == _sha(path) and rec["status"] == "done"
    # the summary table (Parquet and CSV) has one row per mesh with the records' numbers
    import pyarrow.csv as pacsv
    import pyarrow.parquet as pq

    table = pq.read_table(s.parquet).to_pylist()
    assert [row["mesh"] for row in table] == [r.mesh for r in s.records]
    for row in table:
        r = by_name[row["mesh"]]
        assert row["status"] == r.status and row["job"] == "spectrum"
        if r.status == "done":
            assert row["lb_1"] == r.numbers["lb_1"] and row["V"] == 162
        else:
            assert row["lb_1"] is None and row["error"] == r.error
    assert pacsv.read_csv(s.csv).num_rows == 3
    # resume reruns only the failed mesh; other options are other work
    again = batch.run_batch("spectrum", [folder], out, scheduler=cl.scheduler_address,
                            options={"k": 12, "dirac_k": 5}, resume=True)
    assert (again.executed, again.skipped, again.failed) == (1, 2, 1)
    other = batch.run_batch("spectrum", [folder], out, scheduler=cl.scheduler_address,
                            options={"k": 10, "dirac_k": 5}, resume=True)
    assert (other.executed, other.done) == (3, 2)
    assert np.load(other.records[1].arrays)["lb_eigenvalues"].shape == (10,)


def test_spin_matches_serial_and_resume_recomputes_nothing(cluster, tmp_path):
    from qsa_jax.spin import spin_transform

    cl, _ = cluster
    folder = _write_spheres(tmp_path / "in", 3)
    out = tmp_path / "out"
    s = batch.run_batch("spin", [folder], out, scheduler=cl.scheduler_address, rho=RHO)
    assert (s.done, s.failed) == (3, 0)
    for r in s.records:
        mesh = load_mesh(r.inputs[0])
        rho = evaluate_expression(RHO, np.asarray(mesh.vertices))
        serial = spin_transform(mesh, rho, warm_start=False)
        data = np.load(r.arrays)
        assert _rel(data["vertices"], serial.vertices) < 1e-8
        assert np.isclose(r.numbers["eigenvalue"], float(serial.eigenvalue), rtol=1e-8)
        written = load_mesh(str(out / f"{r.mesh}.spin.obj"))
        assert np.array_equal(written.faces, mesh.faces)
        assert np.max(np.abs(np.asarray(written.vertices) - data["vertices"])) < 1e-14

    stamps = {p: os.stat(p).st_mtime_ns for p in map(str, out.iterdir())
              if not p.endswith((".csv", ".parquet"))}
    again = batch.run_batch("spin", [folder], out, scheduler=cl.scheduler_address, rho=RHO,
                            resume=True)
    assert (again.executed, again.skipped, again.done, again.failed) == (0, 3, 0, 0)
    assert {p: os.stat(p).st_mtime_ns for p in stamps} == stamps  # nothing rewritten
    assert [r.numbers for r in again.records] == [r.numbers for r in s.records]

    # a changed input file is recomputed, and only that one
    v, f = icosphere(2, perturb=0.08, seed=9)
    save_mesh(str(folder / "sphere1.off"), Mesh(v, f), overwrite=True)
    third = batch.run_batch("spin", [folder], out, scheduler=cl.scheduler_address, rho=RHO,
                            resume=True)
    assert (third.executed, third.done, third.skipped) == (1, 1, 2)
    assert [r.mesh for r in third.records if r.status == "done"] == ["sphere1"]
    # another ρ is other work: everything runs
    fourth = batch.run_batch("spin", [folder], out, scheduler=cl.scheduler_address,
                             rho="1.5*cos(2*z)", resume=True)
    assert (fourth.executed, fourth.done) == (3, 3)


def test_rho_files_equal_expression(cluster, tmp_path):
    cl, _ = cluster
    folder = _write_spheres(tmp_path / "in", 2)
    rho_dir = tmp_path / "rho"
    rho_dir.mkdir()
    for i in range(2):
        mesh = load_mesh(folder / f"sphere{i}.off")
        values = evaluate_expression(RHO, np.asarray(mesh.vertices))
        np.savetxt(rho_dir / f"sphere{i}.txt", values, fmt="%.17g")
    s = batch.run_batch("spin", [folder], tmp_path / "out", scheduler=cl.scheduler_address,
                        rho_dir=rho_dir)
    e = batch.run_batch("spin", [folder], tmp_path / "out_expr",
                        scheduler=cl.scheduler_address, rho=RHO)
    assert s.done == e.done == 2
    for a, b in zip(s.records, e.records):
        assert len(a.hashes) == 2 and a.hashes[1] == _sha(rho_dir / f"{a.mesh}.txt")
        assert _rel(np.load(a.arrays)["vertices"], np.load(b.arrays)["vertices"]) < 1e-9


def _worker_running(client, name, timeout=120.0):
    """(address, pid) of the worker processing the task of mesh ``name``."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        for address, keys in client.processing().items():
            if any(str(k).startswith(f"qsa-{name}-") for k in keys):
                try:
                    return address, client.run(os.getpid, workers=[address])[address]
                except OSError:  # a worker just killed, not yet removed by the scheduler
                    pass
        time.sleep(0.05)
    raise AssertionError(f"the task of {name} never started")


def _spectrum_while(cl, folder, out, k, kill):
    """Run a spectrum batch in a thread while ``kill()`` kills workers; its summary."""
    box = {}

    def target():
        try:
            box["summary"] = batch.run_batch("spectrum", [folder], out, options={"k": k},
                                             scheduler=cl.scheduler_address)
        except BaseException as exc:  # re-raised below
            box["error"] = exc

    thread = threading.Thread(target=target)
    thread.start()
    kill()
    thread.join(300)
    assert not thread.is_alive()
    if "error" in box:
        raise box["error"]
    return box["summary"]


def test_killed_worker_task_is_retried_and_batch_completes(cluster, tmp_path):
    from qsa_jax.spectral import laplace_beltrami_eigenpairs

    cl, client = cluster
    folder = _write_spheres(tmp_path / "in", 4, subdivisions=3)
    killed = []

    def kill():
        killed.append(_worker_running(client, "sphere2")[1])
        os.kill(killed[0], signal.SIGKILL)

    s = _spectrum_while(cl, folder, tmp_path / "out", 30, kill)
    assert (s.done, s.failed) == (4, 0)
    r = {r.mesh: r for r in s.records}["sphere2"]
    mu, _ = laplace_beltrami_eigenpairs(load_mesh(r.inputs[0]), 30)
    assert _rel(np.load(r.arrays)["lb_eigenvalues"], mu) < 1e-9
    client.wait_for_workers(2, timeout=120)  # the nanny restarted the killed process
    assert killed[0] not in client.run(os.getpid).values()


@pytest.mark.slow
def test_worker_dying_twice_is_recorded_failed(cluster, tmp_path):
    cl, client = cluster
    folder = _write_spheres(tmp_path / "in", 3, subdivisions=4)

    def kill():
        _, first = _worker_running(client, "sphere0")
        os.kill(first, signal.SIGKILL)
        deadline = time.monotonic() + 120
        while True:  # the retry, on the other worker or the restarted one
            _, second = _worker_running(client, "sphere0")
            if second != first:
                break
            assert time.monotonic() < deadline
            time.sleep(0.05)
        os.kill(second, signal.SIGKILL)

    s = _spectrum_while(cl, folder, tmp_path / "out", 40, kill)
    by_name = {r.mesh: r for r in s.records}
    assert by_name["sphere0"].status == "failed"
    assert by_name["sphere0"].error.startswith("KilledWorker:")
    assert json.load(open(by_name["sphere0"].record))["status"] == "failed"
    assert [by_name[f"sphere{i}"].status for i in (1, 2)] == ["done", "done"]
    client.wait_for_workers(2, timeout=120)


def test_cli_batch_and_errors(cluster, tmp_path, capsys):
    cl, _ = cluster
    folder = _write_spheres(tmp_path / "in", 2, corrupt=True)
    out = tmp_path / "out"
    assert main(["batch", "info", str(folder), "--out", str(out), "--scheduler",
                 cl.scheduler_address, "--quiet"]) == 0
    last = capsys.readouterr().out.strip().splitlines()[-1]
    assert last.startswith("2 done, 0 skipped, 1 failed")
    rec = json.load(open(out / "sphere1.info.json"))
    assert rec["numbers"]["V"] == 162 and rec["numbers"]["genus"] == 0
    mesh = load_mesh(folder / "sphere1.off")
    p = np.asarray(mesh.vertices)[mesh.faces]
    area = 0.5 * np.linalg.norm(np.cross(p[:, 1] - p[:, 0], p[:, 2] - p[:, 0]), axis=1).sum()
    assert np.isclose(rec["numbers"]["area"], area, rtol=1e-12)
    # --strict: the failure is an error (one line, exit 2); --resume skips the two done ones
    assert main(["batch", "info", str(folder), "--out", str(out), "--scheduler",
                 cl.scheduler_address, "--quiet", "--resume", "--strict"]) == 2
    captured = capsys.readouterr()
    assert captured.out.strip().splitlines()[-1].startswith("0 done, 2 skipped, 1 failed")
    err = captured.err.strip().splitlines()
    assert err[-1].startswith("qsa batch: error: 1 of 3 meshes failed")
    assert err[0].startswith("corrupt: failed: MeshError:")  # the failure, as it happened
    # validation happens before anything runs
    for argv, words in [(["spin", str(folder)], "exactly one of rho"),
                        (["spin", str(folder), "--rho", "os.system(1)"], "not allowed"),
                        (["spectrum", str(tmp_path / "missing")], "no such file"),
                        (["spectrum", str(folder), "--option", "kk=3"], "no option kk"),
                        (["fit", str(folder)], "pairs"),
                        (["encode", str(folder), "--option", "steps=3"], "no option steps"),
                        (["encode", str(folder), "--option", "solver=nope"],
                         "encode option solver must be one of exact, fixed"),
                        (["info", str(folder), "--out", str(folder)], "holds input files"),
                        (["info", str(folder), "--workers", "2", "--scheduler",
                          cl.scheduler_address], "not both")]:
        if "--out" not in argv:
            argv = [*argv, "--out", str(tmp_path / "never")]
        assert main(["batch", *argv]) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and words in err[0], (argv, err)
    assert not (tmp_path / "never").exists()


@pytest.mark.slow
def test_fit_pairs_match_serial(cluster, tmp_path):
    from qsa_jax.fit import fit_curvature_potential
    from qsa_jax.spin import spin_transform

    cl, _ = cluster
    v, f = icosphere(1, perturb=0.05, seed=3)
    source = Mesh(v, f)
    target = spin_transform(source, evaluate_expression("1.5*sin(2*x)", v)).mesh
    save_mesh(str(tmp_path / "src.off"), source)
    save_mesh(str(tmp_path / "tgt.off"), target)
    (tmp_path / "pairs.txt").write_text("src.off tgt.off  # source target\n")
    s = batch.run_batch("fit", [tmp_path / "pairs.txt"], tmp_path / "out", pairs=True,
                        scheduler=cl.scheduler_address)
    (r,) = s.records
    assert r.status == "done" and r.mesh == "src__tgt"
    serial = fit_curvature_potential(load_mesh(tmp_path / "src.off"),
                                     load_mesh(tmp_path / "tgt.off"), max_steps=30)
    data = np.load(r.arrays)
    assert np.max(np.abs(data["vertices"] - serial.vertices)) < 1e-8
    assert r.numbers["distance"] < 1e-8 and np.isclose(r.numbers["steps"], serial.steps)
