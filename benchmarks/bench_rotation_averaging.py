"""Rotation averaging: so3jax.averaging against gtsam on sphere2500, and synthetic graphs.

    python benchmarks/bench_rotation_averaging.py            # full (Shonan takes ~15 s)
    python benchmarks/bench_rotation_averaging.py --quick    # no Shonan, sizes 1e3 and 1e4

sphere2500 (gtsam wheel, 2500 poses, 4949 edges): error to the ground truth (the
ground-truth edges chained from node 0) after aligning with the L1 median of the
per-node offsets, the chordal cost sum ||R_i R_ij - R_j||_F^2 with unit weights
(gtsam's Shonan cost of the same rotations is printed beside it), and wall time.
so3jax's time is the second call of ``average_rotations``; compile time is the first
call minus the second. gtsam: ``InitializePose3.computeOrientationsChordal`` with a
prior on node 0, and ``ShonanAveraging3`` (certifiably optimal, p from 3 to 10).

Scaling: synthetic graphs (a chain plus random edges, mean degree 10, 5 deg noise)
of 1e3, 1e4 and 1e5 nodes; time, iterations, CG steps, error and the process's peak RSS.
"""

from __future__ import annotations

import argparse
import resource
import time

import jax

jax.config.update("jax_enable_x64", True)

import numpy as np  # noqa: E402

from so3jax import averaging  # noqa: E402


def timed(fn, *args, **kwargs):
    start, cpu = time.perf_counter(), time.process_time()
    out = jax.block_until_ready(fn(*args, **kwargs))
    return out, time.perf_counter() - start, time.process_time() - cpu


def peak_rss_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024


def gtsam_chordal(gtsam, path: str) -> np.ndarray:
    """gtsam ``InitializePose3.computeOrientationsChordal`` with a prior on node 0."""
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


def sphere2500(run_shonan: bool) -> None:
    try:
        import gtsam
    except ImportError:
        print("gtsam is not installed: skipping sphere2500 (pip install gtsam)")
        return
    path = gtsam.findExampleDataFile("sphere2500.txt")
    graph = averaging.load_pose_graph(path)
    truth = averaging.load_pose_graph(gtsam.findExampleDataFile("sphere2500_groundtruth.txt"))
    R_gt = averaging.chain_rotations(truth.edges, truth.R_rel, truth.num_nodes)
    ones = np.ones(len(graph.edges))
    args = (graph.edges, graph.R_rel, graph.num_nodes)
    options = averaging.AveragingOptions(cost="chordal")
    _, first, _ = timed(averaging.average_rotations, *args, options=options)
    sol, seconds, cpu = timed(averaging.average_rotations, *args, options=options)
    init_options = averaging.AveragingOptions(refine=False)
    _, first_init, _ = timed(averaging.average_rotations, *args, options=init_options)
    init, t_init, _ = timed(averaging.average_rotations, *args, options=init_options)
    rows = [
        ("so3jax chordal init", init.R, t_init, first_init - t_init),
        ("so3jax init + refinement", sol.R, seconds, first - seconds),
    ]
    start = time.perf_counter()
    rows.append(("gtsam InitializePose3 chordal", gtsam_chordal(gtsam, path),
                 time.perf_counter() - start, None))  # fmt: skip
    shonan = None
    if run_shonan:
        params = gtsam.ShonanAveragingParameters3(gtsam.LevenbergMarquardtParams.CeresDefaults())
        shonan = gtsam.ShonanAveraging3(path, params)
        start, start_cpu = time.perf_counter(), time.process_time()
        result, _ = shonan.run(shonan.initializeRandomly(), 3, 10)
        t_s, cpu_s = time.perf_counter() - start, time.process_time() - start_cpu
        R_s = np.stack([result.atRot3(k).matrix() for k in sorted(result.keys())])
        rows.append(("gtsam ShonanAveraging3", R_s, t_s, None))
    print(f"\nsphere2500: {graph.num_nodes} poses, {len(graph.edges)} edges (float64)")
    print("errors (deg) after L1-median alignment to ground truth; chordal cost, unit weights")
    print(f"{'method':31s} {'mean':>6s} {'median':>6s} {'chordal cost':>15s} {'Shonan cost':>12s}"
          f" {'time s':>7s} {'compile s':>9s}")  # fmt: skip
    costs = {}
    for name, R_m, t_run, t_comp in rows:
        ev = averaging.evaluate(R_m, R_gt)
        costs[name] = float(averaging.chordal_cost(R_m, graph.edges, graph.R_rel, ones))
        s_cost = f"{shonan_cost(gtsam, shonan, R_m):12.6f}" if shonan is not None else " " * 12
        comp = f"{t_comp:9.2f}" if t_comp is not None else " " * 9
        print(f"{name:31s} {ev.mean_deg:6.3f} {ev.median_deg:6.3f} {costs[name]:15.10f}"
              f" {s_cost} {t_run:7.2f} {comp}")  # fmt: skip
    print(f"so3jax: {int(sol.iterations)} iterations, {int(sol.linear_steps)} CG steps in all")
    if shonan is not None:
        ours, best = costs["so3jax init + refinement"], costs["gtsam ShonanAveraging3"]
        print(f"relative chordal-cost gap (so3jax - Shonan) / Shonan: {(ours - best) / best:+.2e}")
        print(f"speed-up over Shonan (solve, compile apart): {rows[-1][2] / seconds:.1f}x wall,"
              f" {cpu_s / cpu:.1f}x CPU time ({cpu_s:.2f} s / {cpu:.2f} s)")  # fmt: skip


def scaling(sizes) -> None:
    print("\nscaling: synthetic graphs, mean degree 10, 5 deg noise, geodesic cost, float64")
    print(f"{'nodes':>8s} {'edges':>8s} {'solve s':>8s} {'CPU s':>7s} {'compile s':>9s} "
          f"{'iters':>5s} {'CG':>6s} {'median err':>10s} {'peak RSS MB':>11s}")  # fmt: skip
    for n in sizes:
        data = averaging.synthetic_graph(n, degree=10, noise_deg=5.0, seed=n)
        args = (data.edges, data.R_rel, n)
        _, first, _ = timed(averaging.average_rotations, *args)
        sol, seconds, cpu = timed(averaging.average_rotations, *args)
        err = averaging.evaluate(sol.R, data.R_true)
        print(f"{n:8d} {len(data.edges):8d} {seconds:8.2f} {cpu:7.2f} {first - seconds:9.2f} "
              f"{int(sol.iterations):5d} {int(sol.linear_steps):6d} {err.median_deg:10.3f} "
              f"{peak_rss_mb():11.0f}")  # fmt: skip


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="no Shonan; sizes 1e3 and 1e4")
    args = parser.parse_args()
    sphere2500(run_shonan=not args.quick)
    scaling([1_000, 10_000] if args.quick else [1_000, 10_000, 100_000])


if __name__ == "__main__":
    main()
