"""The ``qsa`` command line: argument parsing, one-line errors, safe outputs.

One function per subcommand (``cmd_<name>``), registered in :func:`_parser`; :func:`main` is
the one error boundary of all of them. Every failure prints one line ``qsa CMD: error: ...``
and exits with status 2, unexpected exceptions included (``--debug`` prints the traceback).
Warnings print as one line ``qsa CMD: warning: ...``. Options and every output path (folder,
extension, special files, inputs, ``--overwrite``) are validated before any computation; no
input file (mesh, ρ or scalar file) is ever replaced, and outputs are written to a temporary
file beside the target and then renamed, so an interrupted run never truncates a file.
"""

from __future__ import annotations

import argparse
import ast
import math
import os
import re
import sys
import time
import warnings

import numpy as np

__all__ = ["main", "evaluate_expression"]

#: allowed functions and their number of arguments (never more: a NumPy ufunc's extra
#: positional argument is ``out=``, which would write into the caller's arrays)
_FUNCTIONS = {
    **{name: (getattr(np, name), 1)
       for name in ("sin", "cos", "tan", "exp", "log", "sqrt", "abs", "tanh", "sinh", "cosh",
                    "arctan", "arcsin", "arccos", "sign")},
    **{name: (getattr(np, name), 2) for name in ("arctan2", "minimum", "maximum")},
}
_CONSTANTS = {"pi": np.pi, "e": np.e}
_BINARY = {ast.Add: np.add, ast.Sub: np.subtract, ast.Mult: np.multiply, ast.Div: np.divide,
           ast.Pow: np.power, ast.Mod: np.mod}
_UNARY = {ast.USub: np.negative, ast.UAdd: np.positive}
_MESH_FORMATS = (".obj", ".off", ".ply", ".stl")
_SCALAR_FORMATS = (".txt", ".npy")


class CLIError(Exception):
    """A user error: printed as one line, exit status 2."""


def evaluate_expression(expr: str, points: np.ndarray) -> np.ndarray:
    """Evaluate a safe arithmetic expression in ``x, y, z`` at ``points`` (N, 3).

    Only numbers, ``x``, ``y``, ``z``, ``pi``, ``e``, ``+ - * / ** %`` and the NumPy functions
    sin, cos, tan, exp, log, sqrt, abs, tanh, sinh, cosh, arctan, arcsin, arccos, sign (one
    argument) and arctan2, minimum, maximum (two) are allowed; anything else is rejected (no
    ``eval``; no keywords, no extra arguments). ``points`` is never modified.

    Raises
    ------
    ValueError
        Syntax errors, unknown names or functions, wrong argument counts, an expression too
        long or deeply nested to evaluate, or NaN/infinite values.

    Examples
    --------
    >>> evaluate_expression("4*sin(5*x)", np.zeros((2, 3)))
    array([0., 0.])
    """
    points = np.array(points, dtype=np.float64)  # a private copy: nothing can write back
    points.setflags(write=False)
    names = {"x": points[:, 0], "y": points[:, 1], "z": points[:, 2], **_CONSTANTS}

    def ev(node):
        if isinstance(node, ast.Expression):
            return ev(node.body)
        if isinstance(node, ast.Constant) and type(node.value) in (int, float):
            return float(node.value)
        if isinstance(node, ast.Name):
            if node.id in names:
                return names[node.id]
            raise ValueError(f"expression {expr!r}: unknown name {node.id!r} "
                             "(use x, y, z, pi and e)")
        if isinstance(node, ast.BinOp) and type(node.op) in _BINARY:
            return _BINARY[type(node.op)](ev(node.left), ev(node.right))
        if isinstance(node, ast.UnaryOp) and type(node.op) in _UNARY:
            return _UNARY[type(node.op)](ev(node.operand))
        if isinstance(node, ast.Call) and isinstance(node.func, ast.Name) \
                and node.func.id in _FUNCTIONS:
            func, arity = _FUNCTIONS[node.func.id]
            if node.keywords or len(node.args) != arity or any(
                    isinstance(a, ast.Starred) for a in node.args):
                raise ValueError(f"expression {expr!r}: {node.func.id} takes exactly {arity} "
                                 f"argument{'s' if arity > 1 else ''} and no keywords")
            return func(*[ev(a) for a in node.args])
        raise ValueError(f"expression {expr!r}: {ast.unparse(node)!r} is not allowed "
                         "(use numbers, x, y, z, pi, e, arithmetic and sin/cos/exp/...)")

    try:
        tree = ast.parse(expr, mode="eval")
        with np.errstate(all="ignore"):
            value = np.broadcast_to(np.asarray(ev(tree), dtype=np.float64), (len(points),)).copy()
    except SyntaxError as exc:
        raise ValueError(f"cannot parse expression {expr[:60]!r}: {exc.msg}") from None
    except (RecursionError, MemoryError):
        raise ValueError(f"expression of {len(expr)} characters is too long or too deeply "
                         "nested to evaluate; write ρ to a file instead") from None
    bad = np.flatnonzero(~np.isfinite(value))
    if bad.size:
        raise ValueError(f"expression {expr[:60]!r} is NaN or infinite at {bad.size} points")
    return value


# -- helpers -----------------------------------------------------------------------------------
def _log(message: str, start=[time.perf_counter()]):
    print(f"[{time.perf_counter() - start[0]:7.2f}s] {message}", file=sys.stderr, flush=True)


def _output(path, args, inputs, extensions, what="output"):
    """Validate an output before computing (folder, extension, not an input, --overwrite)."""
    from ._io import check_output

    if path is None:
        return None
    return check_output(path, extensions=extensions, inputs=[p for p in inputs if p],
                        overwrite=args.overwrite, what=what, overwrite_hint="--overwrite")


def _load(path: str):
    from .mesh import load_mesh

    mesh = load_mesh(path)
    _log(f"loaded {path}: V={mesh.n_vertices} F={mesh.n_faces}")
    return mesh


def _looks_like_path(spec: str) -> bool:
    return (os.sep in spec or re.search(r"\.[A-Za-z]\w*$", spec) is not None) \
        and not re.search(r"[()*+\-/ ]", os.path.basename(spec))


def _rho_is_file(spec: str) -> bool:
    return os.path.isfile(spec)


def _read_rho(spec: str, mesh, rho_on: str) -> np.ndarray:
    from .mesh import load_scalar

    sizes = {"vertex": mesh.n_vertices} if rho_on == "vertex" else {"face": mesh.n_faces}
    if _rho_is_file(spec):
        values = load_scalar(spec, sizes, "ρ values")
        _log(f"read rho from {spec} ({values.size} values)")
        return values
    points = np.asarray(mesh.vertices)
    if rho_on == "face":
        points = points[mesh.faces].mean(axis=1)
    try:
        return evaluate_expression(spec, points)
    except ValueError as exc:
        if _looks_like_path(spec):
            raise CLIError(f"--rho {spec}: no such file (and not an expression in x, y, z)") \
                from None
        raise CLIError(f"--rho: {exc}") from None


def _save_scalar(path: str, values: np.ndarray):
    from ._io import atomic_path

    with atomic_path(path) as tmp:
        if path.endswith(".npy"):
            np.save(tmp, values)
        else:
            np.savetxt(tmp, values, fmt="%.17g")


def _save_mesh(path: str, mesh):
    from .mesh import save_mesh

    save_mesh(path, mesh, overwrite=True)  # validated by _output (no input, --overwrite)
    _log(f"wrote {path}")


def _render(path: str, mesh, scalar, title: str, label: str, **options):
    from .viz import render_mesh

    # viz writes the PNG atomically
    render_mesh(np.asarray(mesh.vertices), mesh.faces, scalar, path=path, title=title,
                scalar_label=label, **options)
    _log(f"wrote {path}")


# -- commands ----------------------------------------------------------------------------------
def cmd_info(args):
    from .mesh import mesh_info

    print(mesh_info(_load(args.mesh)))


def cmd_curvature(args):
    from . import geometry

    out = _output(args.output, args, [args.mesh], _SCALAR_FORMATS)
    mesh = _load(args.mesh)
    f = geometry.mean_curvature_half_density if args.half_density else geometry.mean_curvature
    values = np.asarray(f(mesh))
    _save_scalar(out, values)
    name = "half-density" if args.half_density else "mean curvature"
    print(f"{name}: min {values.min():.6g}  max {values.max():.6g}  mean {values.mean():.6g}"
          f"  → {out}")


def cmd_render(args):
    from . import geometry
    from .mesh import load_scalar

    scalar_file = args.scalar not in ("mean_curvature", "half_density", "none")
    out = _output(args.output, args, [args.mesh, args.scalar if scalar_file else None], (".png",))
    mesh = _load(args.mesh)
    scalar_on = "auto"
    if args.scalar == "mean_curvature":
        scalar, label = np.asarray(geometry.mean_curvature(mesh)), "mean curvature H"
    elif args.scalar == "half_density":
        scalar, label = np.asarray(geometry.mean_curvature_half_density(mesh)), "H|df|"
    elif args.scalar == "none":
        scalar, label = None, ""
    else:
        scalar = load_scalar(args.scalar, {"vertex": mesh.n_vertices, "face": mesh.n_faces},
                             "scalar values")
        label = os.path.basename(args.scalar)
        scalar_on = "vertex" if scalar.size == mesh.n_vertices else "face"
    _render(out, mesh, scalar, os.path.basename(args.mesh), label, view=args.view,
            clip_percentile=args.clip, scalar_on=scalar_on)


def _spin_and_report(mesh, rho, rho_on, **options):
    from .spin import spin_diagnostics, spin_transform

    stages = {}

    def progress(event):
        stages[event.stage] = event.seconds
        _log(f"{event.stage:9s} {event.seconds:7.3f} s")

    result = spin_transform(mesh, rho, rho_on=rho_on, progress=progress, **options)
    diag = spin_diagnostics(mesh, result)
    print(f"eigensolver: {int(result.steps)} iterations, relative residual "
          f"{float(result.residual):.2e}, eigenvalue {float(result.eigenvalue):.6g}")
    print(f"poisson residual {diag['poisson_residual']:.3e}; mean angle change "
          f"{diag['angle_change_deg']:.3f}°; |λ|⁴ vs area ratio error {diag['area_ratio_error']:.3e}")
    t = mesh.topology
    if t.genus or t.boundary_loops:
        print(f"closing defect {float(result.period_defect):.3e} (max |period| / loop length over "
              f"{2 * t.genus} handle and {len(t.boundary_loops)} boundary loops)")
    print("time per stage: " + ", ".join(f"{k} {v:.3f}s" for k, v in stages.items())
          + f"; total {sum(stages.values()):.3f}s (a first call includes jit compilation)")
    return result


def cmd_spin(args):
    inputs = [args.mesh, args.rho if _rho_is_file(args.rho) else None]
    out = _output(args.output, args, inputs, _MESH_FORMATS)
    png = _output(args.png, args, inputs, (".png",), "--png")
    mesh = _load(args.mesh)
    rho = _read_rho(args.rho, mesh, args.rho_on)
    result = _spin_and_report(
        mesh, rho, args.rho_on, normalize=args.normalize, generalized=args.generalized,
        placement=args.placement, tol=args.tol, max_steps=args.max_steps,
        conventions=args.conventions, strict=args.strict)
    _save_mesh(out, result.mesh)
    if png:
        _render(png, result.mesh, np.asarray(result.rho), "spin transformation", "ρ", view="iso")


def _load_target(path: str):
    """A fit target: a mesh, or a point cloud (.xyz text with x y z first, or a face-less .ply)."""
    from .mesh import MeshError

    if path.lower().endswith(".xyz"):
        try:
            points = np.loadtxt(path, dtype=np.float64, ndmin=2)
        except (OSError, ValueError) as err:
            raise MeshError(f"cannot read the point file {path}: {err}") from err
        if points.shape[1] < 3:
            raise MeshError(f"{path}: expected x y z per line, got {points.shape[1]} columns")
        _log(f"loaded {path}: {len(points)} points")
        return points[:, :3]
    if path.lower().endswith(".ply"):
        import trimesh

        if not os.path.isfile(path):
            raise MeshError(f"{path} does not exist")
        try:
            loaded = trimesh.load(path, process=False)
        except (OSError, ValueError, KeyError, IndexError, TypeError) as err:
            raise MeshError(f"cannot read {path} as a PLY point cloud or mesh: {err} (check the "
                            "file's header, or give the points as .xyz text)") from err
        if isinstance(loaded, trimesh.PointCloud):
            _log(f"loaded {path}: {len(loaded.vertices)} points")
            return np.asarray(loaded.vertices, dtype=np.float64)
    return _load(path)


def _describe_target(target) -> str:
    if isinstance(target, np.ndarray):
        return f"point cloud of {len(target)} points"
    return f"mesh, {target.n_vertices} vertices"


def cmd_fit(args):
    from .fit import fit_curvature_potential

    inputs = [args.source, args.target]
    out = _output(args.output, args, inputs, _SCALAR_FORMATS)
    out_mesh = _output(args.out_mesh, args, inputs, _MESH_FORMATS, "--out-mesh")
    png = _output(args.png, args, inputs, (".png",), "--png")
    source, target = _load(args.source), _load_target(args.target)
    if args.loss == "chamfer" and args.solver != "bfgs":
        method = (f"ICP on the chamfer loss ({_describe_target(target)}), {args.solver} on "
                  "each assignment")
    elif args.loss == "varifold" and not isinstance(target, np.ndarray):
        method = (f"BFGS on the varifold loss ({source.n_faces} x {target.n_faces} kernel "
                  "evaluations per evaluation)")
    elif args.loss != "vertices":
        method = f"BFGS on the {args.loss} loss"
    else:
        method = args.solver if args.no_newton else f"Newton on (rho, lambda), then {args.solver}"
    _log(f"fitting rho: {method} (max {args.max_steps} steps)")
    fit = fit_curvature_potential(
        source, target, loss=args.loss, solver=args.solver, max_steps=args.max_steps,
        smoothness=args.smoothness,
        precondition=None if args.precondition == "none" else args.precondition,
        newton=False if args.no_newton else None,
        progress=lambda e: _log(f"{e.stage} {e.step:3d}: loss {e.value:.6e}"))
    _save_scalar(out, np.asarray(fit.rho))
    print(f"{fit.solver}: {fit.steps} steps, {'converged' if fit.converged else 'NOT converged'}; "
          f"loss {fit.loss:.3e}; distance to target {fit.distance:.3e} (relative to radius); "
          f"gradient ratio {fit.gradient_ratio:.1e} "
          f"({'stationary' if fit.stationary else 'NOT stationary'}); start {fit.start} → {out}")
    fitted = source.with_vertices(fit.vertices)
    if out_mesh:
        _save_mesh(out_mesh, fitted)
    if png:
        _render(png, fitted, fit.rho, f"fitted ρ (distance {fit.distance:.2e})", "ρ", view="iso")


def cmd_aiap(args):
    from .aiap import aiap_from_args

    inputs = [args.source, args.rho, args.target_pose]
    out = _output(args.output, args, inputs, _MESH_FORMATS)
    options = {k: v for k, v in (("formulation", args.formulation), ("solver", args.solver))
               if v is not None}
    result = aiap_from_args(args.source, rho_path=args.rho, target_pose_path=args.target_pose,
                            output=out, weight=args.weight, overwrite=args.overwrite or
                            args.path is None, path_frames=args.path, progress=_log, **options)
    if args.path is not None:
        pose = ("" if np.isnan(result.target_distance) else
                f" (linear interpolation {np.max(result.linear_edge_distortion):.4f}); RMS to "
                f"the pose at t=1 {result.target_distance:.4f}")
        print(f"aiap path: {len(result.ts)} frames, {int(result.steps.sum())} steps; edge "
              f"distortion max {result.edge_distortion.max():.4f}{pose} → {out}")
        return
    m = result.metrics
    print(f"aiap ({result.formulation}/{result.solver}, weight {result.weight:g}): "
          f"{result.steps} steps, "
          f"{'converged' if result.converged else 'NOT converged'}; edge distortion mean "
          f"{m['edge_mean']:.4f} max {m['edge_max']:.4f}; area distortion mean {m['area_mean']:.4f}; "
          f"angle change {m['angle_mean_deg']:.3f}°; ρ misfit {m['rho_misfit']:.3e} → {out}")


def cmd_demo(args):
    import trimesh

    from .mesh import Mesh

    os.makedirs(args.output_dir, exist_ok=True)
    sphere = trimesh.creation.icosphere(args.subdivisions)
    mesh = Mesh(sphere.vertices, sphere.faces)
    expr = "12*sin(4*x)*sin(4*y)*sin(4*z)"
    print(f"demo: spin transformation of a unit icosphere (V={mesh.n_vertices}, "
          f"F={mesh.n_faces}) by ρ = {expr} per vertex")
    rho = evaluate_expression(expr, sphere.vertices)
    result = _spin_and_report(mesh, rho, "vertex")
    obj = os.path.join(args.output_dir, "demo_spin.obj")
    png = os.path.join(args.output_dir, "demo_spin.png")
    _save_mesh(obj, result.mesh)
    _render(png, result.mesh, np.asarray(result.rho), f"ρ = {expr}", "ρ", view="iso")
    print(f"wrote {obj} and {png}")


def cmd_batch(args):
    from . import batch

    options = {}
    for item in args.option:
        key, sep, text = item.partition("=")
        if not sep or not key:
            raise CLIError(f"--option {item!r}: use KEY=VALUE")
        try:
            options[key] = ast.literal_eval(text)
        except (ValueError, SyntaxError):
            options[key] = text  # a bare word such as gauss_newton
    _, items = batch.check_batch(args.job, args.inputs, options=options, rho=args.rho,
                                 rho_dir=args.rho_dir, pairs=args.pairs, out=args.out,
                                 workers=args.workers, scheduler=args.scheduler,
                                 threads=args.threads)
    try:
        from tqdm import tqdm
    except ImportError:
        raise CLIError("qsa batch needs tqdm, dask.distributed and pyarrow; "
                       "pip install 'qsa_jax[batch]'") from None
    with tqdm(total=len(items), unit="mesh", desc=f"qsa batch {args.job}", file=sys.stderr,
              disable=args.quiet) as bar:
        def progress(message):
            bar.update(1)
            if ": failed" in message:
                bar.write(message, file=sys.stderr)

        summary = batch.run_batch(
            args.job, args.inputs, args.out, options=options, rho=args.rho, rho_dir=args.rho_dir,
            pairs=args.pairs, workers=args.workers, scheduler=args.scheduler,
            threads=args.threads, resume=args.resume, strict=False, progress=progress)
    print(f"{summary.line()} ({summary.seconds:.1f} s) → {summary.csv}")
    if args.strict and summary.failed:
        raise CLIError(f"{summary.failed} of {len(summary.records)} meshes failed; "
                       f"see {summary.csv}")


# -- options -----------------------------------------------------------------------------------
def _number(kind, low=None, low_open=False, high=None):
    """An argparse type: a finite ``kind`` within the bounds (checked before any work)."""

    def parse(text):
        try:
            value = kind(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{text!r} is not a{'n integer' if kind is int else ' number'}") from None
        if not math.isfinite(value):
            raise argparse.ArgumentTypeError(f"{text!r} is not a finite number")
        if low is not None and (value <= low if low_open else value < low):
            raise argparse.ArgumentTypeError(f"{text} must be {'>' if low_open else '>='} {low:g}")
        if high is not None and value > high:
            raise argparse.ArgumentTypeError(f"{text} must be <= {high:g}")
        return value

    return parse


class _Parser(argparse.ArgumentParser):
    """Usage errors as one line (``qsa CMD: error: ...``, status 2), like every other error."""

    def error(self, message):
        self.exit(2, f"{self.prog}: error: {message} (see {self.prog} --help)\n")


def cmd_flow(args):
    from .flow import FlowError, willmore_flow

    out = _output(args.output, args, [args.mesh], _MESH_FORMATS)
    png = _output(args.png, args, [args.mesh], (".png",), "--png")
    mesh = _load(args.mesh)
    try:
        path = willmore_flow(mesh, max_steps=args.steps, tau=args.tau, progress=_log)
    except FlowError as exc:
        raise CLIError(str(exc)) from exc
    _save_mesh(out, path.mesh)
    _log(f"flow: {path.steps} steps, W/4pi - 1 = "
         f"{float(path.willmore[-1]) / (4 * np.pi) - 1:.3g}, roundness {float(path.roundness[-1]):.3g}")
    if png:
        from .viz import render_flow_strip

        titles = [f"step {k}: W/4π={float(w) / (4 * np.pi):.3f}" for k, w in enumerate(path.willmore)]
        render_flow_strip(path.vertices, mesh.faces, path=png, titles=titles)
        _log(f"wrote {png}")


def _parser() -> argparse.ArgumentParser:
    from . import __version__

    p = _Parser(prog="qsa", description="Quaternionic shape analysis (qsa_jax).")
    p.add_argument("--version", action="version", version=f"qsa_jax {__version__}")
    p.add_argument("--debug", action="store_true",
                   help="print the full traceback of an error (for bug reports)")
    sub = p.add_subparsers(dest="command", required=True)

    def command(name, func, help):
        c = sub.add_parser(name, help=help, description=help)  # a _Parser too
        c.set_defaults(func=func)
        return c

    def overwrite(c):
        c.add_argument("--overwrite", action="store_true",
                       help="replace existing outputs (an input file is never replaced)")

    c = command("info", cmd_info, "print V, F, boundary loops, components, genus, area, orientation")
    c.add_argument("mesh")

    c = command("curvature", cmd_curvature, "write per-vertex mean curvature (or half-density)")
    c.add_argument("mesh")
    c.add_argument("-o", "--output", required=True, help=".txt (one value per line) or .npy")
    c.add_argument("--half-density", action="store_true", help="H|df| = H √A (Eq. 4.12)")
    overwrite(c)

    c = command("render", cmd_render, "render a mesh with a scalar field to PNG (headless)")
    c.add_argument("mesh")
    c.add_argument("--scalar", default="mean_curvature",
                   help="mean_curvature | half_density | none | FILE (.txt or .npy) with one "
                        "value per vertex or face")
    c.add_argument("-o", "--output", required=True, help="PNG file")
    c.add_argument("--view", default="front")
    c.add_argument("--clip", type=_number(float, 0, high=100), default=95.0,
                   help="percentile clipping of the colours (0-100)")
    overwrite(c)

    c = command("spin", cmd_spin, "spin-transform a connected mesh (any genus, holes allowed) by ρ")
    c.add_argument("mesh")
    c.add_argument("--rho", required=True,
                   help="FILE (.txt one value per line, or .npy) or an expression in x, y, z")
    c.add_argument("--rho-on", choices=("vertex", "face"), default="vertex",
                   help="ρ per vertex (the thesis, default) or per face (Crane)")
    c.add_argument("-o", "--output", required=True, help="output mesh (.obj, .off, .ply, .stl)")
    c.add_argument("--png", help="also render the result coloured by ρ to this PNG")
    c.add_argument("--conventions", choices=("qsa_jax", "spinxform"), default="qsa_jax",
                   help="defaults of the next three options: qsa_jax (generalized, mean, area) "
                        "or Crane's SpinXForm (no-generalized, none, spinxform)")
    c.add_argument("--normalize", choices=("mean", "project", "none"),
                   help="remove ρ's area-weighted mean, its projection on {1, N}, or use it as given")
    c.add_argument("--generalized", action=argparse.BooleanOptionalAction, default=None,
                   help="solve E λ = γ M_V λ (mesh adjoint) or, with --no-generalized, E λ = γ λ")
    c.add_argument("--placement", choices=("area", "unit_radius", "spinxform", "none"),
                   help="keep the input's centroid and area; radius 1 about the area centroid; "
                        "radius 1 about the vertex mean (SpinXForm); or the raw solution")
    c.add_argument("--tol", type=_number(float, 0, low_open=True), default=1e-10,
                   help="relative eigen-residual tolerance (default 1e-10)")
    c.add_argument("--max-steps", type=_number(int, 1), default=200,
                   help="eigensolver iteration limit (default 200)")
    c.add_argument("--strict", action="store_true",
                   help="fail (exit 2) instead of warning when the result fails the health "
                        "check (large Poisson or eigen residual)")
    overwrite(c)

    c = command("fit", cmd_fit, "fit ρ so that spin(SOURCE, ρ) matches TARGET")
    c.add_argument("source")
    c.add_argument("target", help="a mesh (same faces for --loss vertices), or for --loss chamfer "
                   "a point file (.xyz, point-cloud .ply)")
    c.add_argument("--loss", default="vertices", choices=("vertices", "chamfer", "varifold"),
                   help="vertex distance (same faces), or a correspondence-free loss")
    c.add_argument("-o", "--output", required=True, help="ρ file, one value per vertex (.txt or .npy)")
    c.add_argument("--out-mesh", help="also write the fitted mesh")
    c.add_argument("--png", help="also render the fitted mesh coloured by ρ")
    c.add_argument("--solver", default="newton_cg",
                   choices=("newton_cg", "sparse_gauss_newton", "levenberg_marquardt",
                            "gauss_newton", "bfgs"),
                   help="solver after a Newton stall (default: reduced Gauss-Newton in rho on "
                        "the aligned distance, to a stationary point)")
    c.add_argument("--max-steps", type=_number(int, 1), default=30,
                   help="iteration limit of Newton and of the solver (>= 1)")
    c.add_argument("--smoothness", type=_number(float, 0), default=0.0,
                   help="weight of the cotangent Dirichlet energy of ρ (>= 0)")
    c.add_argument("--precondition", default="area", choices=("area", "laplacian", "none"),
                   help="CG preconditioner of the Levenberg-Marquardt steps")
    c.add_argument("--no-newton", action="store_true",
                   help="skip Newton's method on (rho, lambda) and use --solver alone")
    overwrite(c)

    c = command("aiap", cmd_aiap, "as-isometric-as-possible spin transformation (Ch. 7)")
    c.add_argument("source")
    group = c.add_mutually_exclusive_group(required=True)
    group.add_argument("--rho", help="ρ file (.txt or .npy), one value per vertex")
    group.add_argument("--target-pose", help="mesh with the same faces; ρ from Eq. 3.6")
    c.add_argument("-o", "--output", required=True, help="output mesh")
    c.add_argument("--weight", type=_number(float, 0, low_open=True),
                   help="weight of the ρ misfit (> 0)")
    c.add_argument("--formulation", choices=("potential", "sphere"),
                   help="exact spin transformations (potential, default) or unit λ (sphere)")
    c.add_argument("--solver", choices=("newton_cg", "lbfgs", "newton"),
                   help="potential: newton_cg (default, reduced Gauss–Newton), lbfgs or newton (joint)")
    c.add_argument("--path", type=_number(int, 2), metavar="N",
                   help="pose path: N frames t = 0..1 (OUT_000.ext ...) and a PNG strip OUT_path.png")
    overwrite(c)

    c = command("flow", cmd_flow, "Willmore flow in curvature space (conformal, to a sphere)")
    c.add_argument("mesh")
    c.add_argument("-o", "--output", required=True, help="output mesh (the last frame)")
    c.add_argument("--steps", type=_number(int, 1), default=10, help="step budget")
    c.add_argument("--tau", type=_number(float, 0, low_open=True), default=1.0,
                   help="time step (adaptive: halves on rejection)")
    c.add_argument("--png", help="strip of frames (PNG)")
    overwrite(c)

    c = command("demo", cmd_demo, "spin-transform a generated sphere; writes OBJ and PNG")
    c.add_argument("--output-dir", default="qsa_demo")
    c.add_argument("--subdivisions", type=_number(int, 0, high=7), default=4)

    c = command("batch", cmd_batch, "run a job over a collection of meshes on Dask "
                "(one result per mesh + a summary table)")
    c.add_argument("job", choices=("info", "curvature", "spectrum", "spin", "fit", "aiap",
                                   "encode"))
    c.add_argument("inputs", nargs="+", help="mesh files and folders; with --pairs, text files "
                   "of 'SOURCE TARGET' lines")
    c.add_argument("--out", required=True, help="output folder (one record per mesh)")
    c.add_argument("--workers", type=_number(int, 1), help="local worker processes (default: CPU count)")
    c.add_argument("--scheduler", help="address of an existing Dask scheduler, tcp://host:8786")
    c.add_argument("--resume", action="store_true", help="skip meshes done with the same "
                   "inputs and options")
    rho = c.add_mutually_exclusive_group()
    rho.add_argument("--rho", help="spin/aiap: expression in x, y, z")
    rho.add_argument("--rho-dir", help="spin/aiap: folder of per-mesh ρ files STEM.txt|STEM.npy")
    c.add_argument("--pairs", action="store_true", help="inputs are pair lists (fit; aiap by "
                   "target pose)")
    c.add_argument("--option", action="append", default=[], metavar="KEY=VALUE",
                   help="job option, e.g. k=30 (spectrum), rho_on=face (spin); repeatable")
    c.add_argument("--threads", type=_number(int, 1), default=1, help="BLAS threads per worker")
    c.add_argument("--strict", action="store_true", help="exit 2 if a mesh failed")
    c.add_argument("--quiet", action="store_true", help="no progress bar")
    return p


# -- the error boundary ------------------------------------------------------------------------
#: (API wording, command-line wording, commands it applies to or None for all)
_CLI_WORDING = [
    (r"raise max_iter \(max_steps of spin_transform\) or loosen tol", "raise --max-steps or loosen "
     "--tol", ("spin", "demo")),
    (r"raise max_iter \(max_steps of spin_transform\) or loosen tol", "the command line has no "
     "option for this; the Python API's max_steps and tol control it", None),
    (r"\(or rho_on='(vertex|face)'\)", r"(or --rho-on \1)", ("spin",)),
    (r"; pass one value per (vertex|face) \(or rho_on='(vertex|face)'\)", r"; give one value per \1", None),
    (r"remove them with qsa_jax\.drop_unreferenced\(mesh\) or load_mesh\(\.\.\., "
     r"drop_unreferenced_vertices=True\)", "remove them from the file (e.g. MeshLab's "
     "'Remove Unreferenced Vertices')", None),
    (r" \(qsa_jax\.drop_unreferenced\(mesh\)\)", " from the file", None),
    (r"qsa_jax\.drop_unreferenced\(mesh\) removes them", "remove them from the file", None),
    (r"use qsa_jax\.orient_outward\(mesh\) or load_mesh\(\.\.\., orient='outward'\)",
     "flip the orientation of all faces in the file (e.g. MeshLab's 'Invert Faces Orientation')",
     None),
    (r"flip them \(qsa_jax\.orient_outward\)", "flip the target's faces", None),
    (r"pass scalar_on='vertex' or 'face'", "the file is ambiguous", None),
    (r"pass overwrite=True", "pass --overwrite", None),
    (r"\(strict=True\)", "(--strict)", None),
]


def cli_message(message: str, command: str) -> str:
    """An exception or warning text in command-line words (flags instead of API arguments)."""
    text = str(message).strip().splitlines()[0] if str(message).strip() else ""
    for api, cli, commands in _CLI_WORDING:
        if commands is None or command in commands:
            text = re.sub(api, cli, text)
    return text


def _library_errors():
    from ._io import OutputError
    from .linalg import ConvergenceError, FactorizationError, HealthError
    from .mesh import MeshError

    return (CLIError, MeshError, OutputError, ValueError, FileExistsError, FileNotFoundError,
            IsADirectoryError, PermissionError, ConvergenceError, FactorizationError,
            HealthError)


def main(argv=None) -> int:
    """Run the ``qsa`` command; returns the exit status (0, or 2 on any error)."""
    args = _parser().parse_args(argv)
    command = args.command

    def show_warning(message, category, filename, lineno, file=None, line=None):
        print(f"qsa {command}: warning: {cli_message(message, command)}", file=sys.stderr)

    with warnings.catch_warnings():
        warnings.showwarning = show_warning
        try:
            args.func(args)
        except KeyboardInterrupt:
            print(f"qsa {command}: interrupted", file=sys.stderr)
            return 130
        except Exception as exc:  # the one boundary: every failure is one line and status 2
            if args.debug:
                import traceback

                traceback.print_exc()
            known = isinstance(exc, _library_errors())
            text = cli_message(exc, command) or type(exc).__name__
            if known:
                print(f"qsa {command}: error: {text}", file=sys.stderr)
            else:
                print(f"qsa {command}: unexpected error ({type(exc).__name__}): {text}"
                      + ("" if args.debug else "; rerun with --debug for the traceback"),
                      file=sys.stderr)
            return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
