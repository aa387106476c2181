"""Rotation averaging: so3jax.averaging against gtsam and the classic L1 IRLS, side by side.

    python benchmarks/bench_rotation_averaging.py                 # full (about 30 minutes)
    python benchmarks/bench_rotation_averaging.py --quick         # seconds: small cases only
    python benchmarks/bench_rotation_averaging.py --json out.json

sphere2500 (gtsam wheel, 2500 poses, 4949 edges, no outliers): error to the ground truth
after aligning with the L1 median of the per-node offsets, the chordal cost
sum ||R_i R_ij - R_j||_F^2 with unit weights (gtsam's Shonan cost beside it), wall time
of the second call (compile time: first call minus second). gtsam:
``InitializePose3.computeOrientationsChordal`` with a prior on node 0, and
``ShonanAveraging3`` (certifiably optimal, p from 3 to 10).

Graphs with outliers: random geometric graphs (mean degree about 10, 5 degrees per axis
of inlier noise, i.e. 8.66 degrees rms angle; a share of the edges replaced by
Haar-random rotations) of 1e3, 1e4 and 1e5 nodes, and SfM-like view graphs
(``synthetic_view_graph``: bursts, loop closures, half the outliers 180-degree flips).
Every method runs in its own subprocess, so that its peak resident memory (VmHWM)
is its own; the baseline (interpreter, imports and the graph) is printed beside it.

- so3jax: ``average_rotations`` with default options (robust), float64; second call.
- L1 IRLS (the classic method, after Chatterjee and Govindu, written here with
  scipy.sparse): the chordal relaxation solved by a sparse LU, projected to SO(3), then
  50 iterations of x = argmin sum_k |r_k + x_i - x_j| by reweighted least squares
  (weights 1 / max(|r_k|, 1e-4), one sparse LU per iteration), R <- exp(x) R.
- L1 + GM: the same, then 20 iterations of Geman-McClure with scale 5 degrees.
- gtsam chordal: ``InitializePose3.computeOrientationsChordal`` (graph building apart).
- oracle: so3jax least squares on the inlier edges only (the truth decides them).
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import subprocess
import sys
import time

import jax

jax.config.update("jax_enable_x64", True)

import numpy as np  # noqa: E402
import scipy.sparse as sp  # noqa: E402
import scipy.sparse.linalg as spla  # noqa: E402
from scipy.spatial.transform import Rotation  # noqa: E402

from so3jax import averaging  # noqa: E402
from so3jax.averaging import RESULTS  # noqa: E402


def peak_rss_mb() -> float:
    """Peak resident memory of this process (VmHWM: unlike ru_maxrss, not inherited
    from the parent across exec)."""
    try:
        with open("/proc/self/status") as f:
            for line in f:
                if line.startswith("VmHWM:"):
                    return int(line.split()[1]) / 1024
    except OSError:
        pass
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024


# ---------------------------------------------------------------------------
# The anchors
# ---------------------------------------------------------------------------


def _project(M: np.ndarray) -> np.ndarray:
    U, _, Vt = np.linalg.svd(M)
    D = np.ones(M.shape[:-1])
    D[..., -1] = np.sign(np.linalg.det(U @ Vt))
    return (U * D[..., None, :]) @ Vt


def scipy_chordal(edges: np.ndarray, R_rel: np.ndarray, n: int) -> np.ndarray:
    """min sum_k ||X_i R_k - X_j||_F^2, X_0 = I, by a sparse LU; projected to SO(3)."""
    i, j = edges[:, 0], edges[:, 1]
    m = len(edges)
    eye = np.broadcast_to(np.eye(3), (m, 3, 3))
    # Blocks of the normal matrix of sum_k ||R_k^T Y_i - Y_j||^2 with Y = X^T.
    rows = np.concatenate([i, j, i, j])
    cols = np.concatenate([i, j, j, i])
    blocks = np.concatenate([eye, eye, -R_rel, -np.swapaxes(R_rel, -1, -2)])
    r = np.broadcast_to(3 * rows[:, None, None] + np.arange(3)[None, :, None], blocks.shape)
    c = np.broadcast_to(3 * cols[:, None, None] + np.arange(3)[None, None, :], blocks.shape)
    M = sp.csr_matrix((blocks.ravel(), (r.ravel(), c.ravel())), shape=(3 * n, 3 * n))
    free = np.arange(3, 3 * n)
    rhs = -M[free][:, :3].toarray()  # Y_0 = I moved to the right-hand side
    Y = spla.splu(M[free][:, free].tocsc()).solve(rhs)
    Y = np.concatenate([np.eye(3), Y]).reshape(n, 3, 3)
    return _project(np.swapaxes(Y, -1, -2))


def _residuals(R: np.ndarray, edges: np.ndarray, R_rel: np.ndarray) -> np.ndarray:
    E = R[edges[:, 0]] @ R_rel @ np.swapaxes(R[edges[:, 1]], -1, -2)
    return Rotation.from_matrix(E).as_rotvec()


def _reweighted_steps(R, edges, R_rel, n, weight_fn, iterations):
    i, j = edges[:, 0], edges[:, 1]
    for _ in range(iterations):
        r = _residuals(R, edges, R_rel)
        w = weight_fn(np.linalg.norm(r, axis=1))
        L = sp.csr_matrix(
            (np.concatenate([w, w, -w, -w]),
             (np.concatenate([i, j, i, j]), np.concatenate([i, j, j, i]))),
            shape=(n, n),
        )  # fmt: skip
        g = np.zeros((n, 3))
        np.add.at(g, i, w[:, None] * r)
        np.add.at(g, j, -w[:, None] * r)
        x = np.zeros((n, 3))
        x[1:] = spla.splu(L[1:, 1:].tocsc()).solve(-g[1:])  # node 0 fixed
        R = Rotation.from_rotvec(x).as_matrix() @ R
    return R


def l1_irls(edges, R_rel, n, then_gm: bool = False) -> np.ndarray:
    R = scipy_chordal(edges, R_rel, n)
    R = _reweighted_steps(R, edges, R_rel, n, lambda t: 1 / np.maximum(t, 1e-4), 50)
    if then_gm:
        c2 = np.deg2rad(5.0) ** 2
        R = _reweighted_steps(R, edges, R_rel, n, lambda t: c2**2 / (c2 + t * t) ** 2, 20)
    return R


def gtsam_chordal_from_graph(gtsam, edges, R_rel, n) -> tuple[np.ndarray, float]:
    graph = gtsam.NonlinearFactorGraph()
    noise = gtsam.noiseModel.Isotropic.Sigma(6, 1.0)
    zero = np.zeros(3)
    for (a, b), Rk in zip(edges.tolist(), R_rel, strict=True):
        graph.add(gtsam.BetweenFactorPose3(a, b, gtsam.Pose3(gtsam.Rot3(Rk), zero), noise))
    graph.add(gtsam.PriorFactorPose3(0, gtsam.Pose3(), gtsam.noiseModel.Isotropic.Sigma(6, 1e-6)))
    start = time.perf_counter()
    values = gtsam.InitializePose3.computeOrientationsChordal(
        gtsam.InitializePose3.buildPose3graph(graph)
    )
    seconds = time.perf_counter() - start
    return np.stack([values.atRot3(k).matrix() for k in range(n)]), seconds


# ---------------------------------------------------------------------------
# One case, one method (run in a subprocess)
# ---------------------------------------------------------------------------


def make_graph(kind: str, size: int, outliers: float):
    if kind == "rgg":
        return averaging.random_geometric_graph(
            size, degree=10, noise_deg=5.0 * np.sqrt(3), outlier_fraction=outliers, seed=1
        )
    return averaging.synthetic_view_graph(size, degree=12, outlier_fraction=outliers, seed=1)


def run_case(kind: str, size: int, outliers: float, method: str) -> dict:
    g = make_graph(kind, size, outliers)
    n = g.R_true.shape[0]
    baseline = peak_rss_mb()
    out: dict = {"nodes": n, "edges": len(g.edges), "baseline_mb": baseline}
    args = (g.edges, g.R_rel, n)
    if method in ("so3jax", "oracle"):
        kwargs = {}
        if method == "oracle":
            kwargs = {"weights": (~g.outlier).astype(float),
                      "options": averaging.AveragingOptions(loss=None)}  # fmt: skip
        start = time.perf_counter()
        sol = jax.block_until_ready(averaging.average_rotations(*args, **kwargs))
        first = seconds = time.perf_counter() - start
        if n < 50_000:  # larger graphs: one call, its time including the compilation
            start = time.perf_counter()
            sol = jax.block_until_ready(averaging.average_rotations(*args, **kwargs))
            seconds = time.perf_counter() - start
        R = np.asarray(sol.R)
        flagged = np.asarray(sol.outliers)
        compile_s = first - seconds if first != seconds else None
        out.update(compile_s=compile_s, iterations=int(sol.iterations),
                   linear_steps=int(sol.linear_steps), success=bool(sol.success),
                   result=RESULTS[sol.result].split(":")[0][:40])  # fmt: skip
        if g.outlier.any():
            out.update(precision=float(g.outlier[flagged].mean()) if flagged.any() else 0.0,
                       recall=float(flagged[g.outlier].mean()))  # fmt: skip
    elif method in ("l1_irls", "l1_gm"):
        start = time.perf_counter()
        R = l1_irls(*args, then_gm=method == "l1_gm")
        seconds = time.perf_counter() - start
    elif method == "gtsam_chordal":
        import gtsam

        R, seconds = gtsam_chordal_from_graph(gtsam, *args)
    else:
        raise ValueError(method)
    ev = averaging.evaluate(R, g.R_true)
    out.update(seconds=seconds, mean_deg=ev.mean_deg, median_deg=ev.median_deg,
               peak_mb=peak_rss_mb())  # fmt: skip
    return out


def in_subprocess(kind, size, outliers, method, timeout) -> dict:
    cmd = [sys.executable, __file__, "--case", kind, str(size), str(outliers), method]
    try:
        proc = subprocess.run(cmd, capture_output=True, text=True, timeout=timeout, check=False)
    except subprocess.TimeoutExpired:
        return {"error": f"over {timeout} s"}
    if proc.returncode != 0:
        return {"error": proc.stderr.strip().splitlines()[-1][:80]}
    return json.loads(proc.stdout.strip().splitlines()[-1])


def graphs(cases, methods, timeout) -> list[dict]:
    print("\ngraphs with outliers (float64): error (deg) after L1-median alignment; time s;"
          " peak RSS MB (baseline MB: interpreter, imports, graph)")  # fmt: skip
    head = (f"{'graph':>14s} {'nodes':>7s} {'edges':>8s} {'out':>4s} {'method':>14s} "
            f"{'mean':>6s} {'median':>6s} {'time s':>7s} {'compile':>7s} {'peak MB':>7s} "
            f"{'base MB':>7s}  notes")  # fmt: skip
    print(head)
    rows = []
    for kind, size, outliers in cases:
        for method in methods:
            if size >= 100_000 and method in ("l1_gm", "oracle"):
                continue  # minutes each, and nothing the smaller graphs do not show
            if method == "gtsam_chordal":
                try:
                    import gtsam  # noqa: F401
                except ImportError:
                    continue
            r = in_subprocess(kind, size, outliers, method, timeout)
            r.update(graph=kind, size=size, outliers=outliers, method=method)
            rows.append(r)
            name = f"{kind} {size:g}"
            if "error" in r:
                print(f"{name:>14s} {'':>7s} {'':>8s} {outliers:4.0%} {method:>14s}  {r['error']}")
                continue
            comp = f"{r['compile_s']:7.2f}" if r.get("compile_s") is not None else " " * 7
            if "compile_s" in r and r["compile_s"] is None:
                comp = "in time"
            notes = ""
            if "iterations" in r:
                notes = f"{r['iterations']} it, {r['linear_steps']} CG"
                notes += "" if r["success"] else f", {r['result']}"
            if "precision" in r:
                notes += f", flags P {r['precision']:.2f} R {r['recall']:.2f}"
            print(f"{name:>14s} {r['nodes']:7d} {r['edges']:8d} {outliers:4.0%} {method:>14s} "
                  f"{r['mean_deg']:6.2f} {r['median_deg']:6.2f} {r['seconds']:7.2f} {comp} "
                  f"{r['peak_mb']:7.0f} {r['baseline_mb']:7.0f}  {notes}")  # fmt: skip
    return rows


# ---------------------------------------------------------------------------
# sphere2500
# ---------------------------------------------------------------------------


def gtsam_chordal_g2o(gtsam, path: str) -> np.ndarray:
    graph, _ = gtsam.readG2o(path, True)
    graph.add(gtsam.PriorFactorPose3(0, gtsam.Pose3(), gtsam.noiseModel.Isotropic.Sigma(6, 1e-6)))
    values = gtsam.InitializePose3.computeOrientationsChordal(
        gtsam.InitializePose3.buildPose3graph(graph)
    )
    return np.stack([values.atRot3(k).matrix() for k in sorted(values.keys())])


def shonan_cost(gtsam, shonan, R: np.ndarray) -> float:
    values = gtsam.Values()
    for k, Rk in enumerate(np.asarray(R, np.float64)):
        values.insert(k, gtsam.Rot3(Rk))
    return shonan.cost(values)


def sphere2500(run_shonan: bool) -> list[dict]:
    try:
        import gtsam
    except ImportError:
        print("gtsam is not installed: skipping sphere2500 (pip install gtsam)")
        return []
    path = gtsam.findExampleDataFile("sphere2500.txt")
    graph = averaging.load_pose_graph(path)
    truth = averaging.load_pose_graph(gtsam.findExampleDataFile("sphere2500_groundtruth.txt"))
    R_gt = averaging.chain_rotations(truth.edges, truth.R_rel, truth.num_nodes)
    ones = np.ones(len(graph.edges))
    args = (graph.edges, graph.R_rel, graph.num_nodes)

    def so3jax_row(name, options):
        start = time.perf_counter()
        jax.block_until_ready(averaging.average_rotations(*args, options=options))
        first = time.perf_counter() - start
        start = time.perf_counter()
        sol = jax.block_until_ready(averaging.average_rotations(*args, options=options))
        seconds = time.perf_counter() - start
        return (name, sol.R, seconds, first - seconds)

    rows = [
        so3jax_row("so3jax default (robust)", averaging.AveragingOptions()),
        so3jax_row("so3jax least squares, chordal",
                   averaging.AveragingOptions(loss=None, cost="chordal")),
        so3jax_row("so3jax chordal init only", averaging.AveragingOptions(refine=False)),
    ]
    start = time.perf_counter()
    R_g = gtsam_chordal_g2o(gtsam, path)
    rows.append(("gtsam InitializePose3 chordal", R_g, time.perf_counter() - start, None))
    shonan = None
    if run_shonan:
        params = gtsam.ShonanAveragingParameters3(gtsam.LevenbergMarquardtParams.CeresDefaults())
        shonan = gtsam.ShonanAveraging3(path, params)
        start = time.perf_counter()
        result, _ = shonan.run(shonan.initializeRandomly(), 3, 10)
        t_s = time.perf_counter() - start
        R_s = np.stack([result.atRot3(k).matrix() for k in sorted(result.keys())])
        rows.append(("gtsam ShonanAveraging3", R_s, t_s, None))
    print(f"\nsphere2500: {graph.num_nodes} poses, {len(graph.edges)} edges (float64)")
    print(f"{'method':32s} {'mean':>6s} {'median':>6s} {'chordal cost':>15s} {'Shonan cost':>12s}"
          f" {'time s':>7s} {'compile s':>9s}")  # fmt: skip
    out = []
    for name, R_m, t_run, t_comp in rows:
        ev = averaging.evaluate(R_m, R_gt)
        cost = float(averaging.chordal_cost(R_m, graph.edges, graph.R_rel, ones))
        s_cost = shonan_cost(gtsam, shonan, R_m) if shonan is not None else None
        s_text = f"{s_cost:12.6f}" if s_cost is not None else " " * 12
        comp = f"{t_comp:9.2f}" if t_comp is not None else " " * 9
        print(f"{name:32s} {ev.mean_deg:6.3f} {ev.median_deg:6.3f} {cost:15.10f}"
              f" {s_text} {t_run:7.2f} {comp}")  # fmt: skip
        out.append({"method": name, "mean_deg": ev.mean_deg, "median_deg": ev.median_deg,
                    "chordal_cost": cost, "shonan_cost": s_cost, "seconds": t_run,
                    "compile_s": t_comp})  # fmt: skip
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="no Shonan; small graphs only")
    parser.add_argument("--json", help="write the results here")
    parser.add_argument("--case", nargs=4, help=argparse.SUPPRESS)
    parser.add_argument("--graphs", nargs="*", metavar="KIND:NODES:OUTLIERS",
                        help="only these graph cases (e.g. rgg:100000:0.2), no sphere2500")
    parser.add_argument("--sphere2500", action="store_true",
                        help="with --graphs: run sphere2500 too")
    args = parser.parse_args()
    if args.case:
        kind, size, outliers, method = args.case
        print(json.dumps(run_case(kind, int(size), float(outliers), method)))
        return
    print(f"so3jax averaging benchmark, {os.cpu_count()} CPUs, jax {jax.__version__}")
    results = {}
    if args.sphere2500 or not args.graphs:
        results["sphere2500"] = sphere2500(run_shonan=not args.quick)
    methods = ["so3jax", "l1_irls", "l1_gm", "gtsam_chordal", "oracle"]
    if args.quick:
        cases = [("rgg", 1000, 0.2)]
        methods = ["so3jax", "l1_irls"]
    else:
        cases = [("rgg", s, f) for s in (1_000, 10_000, 100_000) for f in (0.0, 0.2)]
        cases += [("sfm", 3_000, 0.2), ("sfm", 20_000, 0.2)]
    if args.graphs:
        cases = [(k, int(n), float(f)) for k, n, f in (c.split(":") for c in args.graphs)]
    results["graphs"] = graphs(cases, methods, timeout=120 if args.quick else 900)
    if args.json:
        with open(args.json, "w") as f:
            json.dump(results, f, indent=1)


if __name__ == "__main__":
    main()
