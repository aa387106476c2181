"""Rotation averaging: so3jax against gtsam on sphere2500, and scaling on synthetic graphs.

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
of 1e3, 1e4 and 1e5 nodes; time, Gauss-Newton and CG steps, error, XLA's buffer
sizes of the compiled stages and the process's peak RSS.
"""

from __future__ import annotations

import argparse
import importlib.util
import resource
import sys
import time
from pathlib import Path

import jax

jax.config.update("jax_enable_x64", True)

import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

EXAMPLE = Path(__file__).resolve().parents[1] / "examples" / "rotation_averaging.py"
spec = importlib.util.spec_from_file_location("so3jax_example_rotation_averaging", EXAMPLE)
ra = importlib.util.module_from_spec(spec)
sys.modules[spec.name] = ra
spec.loader.exec_module(ra)


def timed(fn, *args, **kwargs):
    start = time.perf_counter()
    out = fn(*args, **kwargs)
    jax.block_until_ready(out)
    return out, time.perf_counter() - start


def timed_cpu(fn, *args, **kwargs):
    """Wall and CPU time of this process (the CPU time is steadier on a shared machine)."""
    start, cpu = time.perf_counter(), time.process_time()
    out = fn(*args, **kwargs)
    jax.block_until_ready(out)
    return out, time.perf_counter() - start, time.process_time() - cpu


def peak_rss_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024


def shonan_cost(shonan, R: np.ndarray) -> float:
    import gtsam

    values = gtsam.Values()
    for k, Rk in enumerate(np.asarray(R, np.float64)):
        values.insert(k, gtsam.Rot3(Rk))
    return shonan.cost(values)


def sphere2500(run_shonan: bool) -> None:
    path = ra.gtsam_data_file("sphere2500.txt")
    if path is None:
        print("gtsam is not installed: skipping sphere2500 (pip install gtsam)")
        return
    import gtsam

    graph = ra.load_pose_graph(path)
    truth = ra.load_pose_graph(ra.gtsam_data_file("sphere2500_groundtruth.txt"))
    R_gt = ra.chain_rotations(truth.edges, truth.R_rel, truth.num_nodes)
    edges, R_rel = jnp.asarray(graph.edges), jnp.asarray(graph.R_rel)
    ones = jnp.ones(len(graph.edges))

    def chordal(R):
        return float(ra._costs_jit(jnp.asarray(R), edges, R_rel, ones)[1])

    args = (graph.edges, graph.R_rel, graph.num_nodes)
    (R, info), t_first = timed(ra.average_rotations, *args, cost="chordal")
    (R, info), t, cpu = timed_cpu(ra.average_rotations, *args, cost="chordal")
    (R0, _), t_init = timed(ra.average_rotations, *args, refine=False)
    # (name, rotations, solve time, compile time)
    rows = [
        ("so3jax chordal init (stage 1)", R0, t_init, None),
        ("so3jax chordal init + GN", R, t, t_first - t),
    ]
    steps = f"so3jax: CG {info['cg_steps']} steps (stage 1); GN steps per solve {info['steps']}"

    start = time.perf_counter()
    R_g = ra.gtsam_chordal(path)
    rows.append(("gtsam InitializePose3 chordal", R_g, time.perf_counter() - start, None))

    shonan = None
    if run_shonan:
        params = gtsam.ShonanAveragingParameters3(gtsam.LevenbergMarquardtParams.CeresDefaults())
        shonan = gtsam.ShonanAveraging3(path, params)
        initial = shonan.initializeRandomly()
        start, start_cpu = time.perf_counter(), time.process_time()
        result, _ = shonan.run(initial, 3, 10)
        t_s = time.perf_counter() - start
        cpu_s = time.process_time() - start_cpu
        R_s = np.stack([result.atRot3(k).matrix() for k in sorted(result.keys())])
        rows.append(("gtsam ShonanAveraging3", R_s, t_s, None))

    print(f"\nsphere2500: {graph.num_nodes} poses, {len(graph.edges)} edges (float64)")
    print("errors (deg) after L1-median alignment to ground truth; chordal cost, unit weights")
    print(
        f"{'method':31s} {'mean':>6s} {'median':>6s} {'chordal cost':>15s} {'Shonan cost':>12s}"
        f" {'time s':>7s} {'compile s':>9s}"
    )
    costs = {}
    for name, R_m, t_run, t_comp in rows:
        ev = ra.evaluate(R_m, R_gt)
        costs[name] = chordal(R_m)
        s_cost = f"{shonan_cost(shonan, R_m):12.6f}" if shonan is not None else f"{'':12s}"
        comp = f"{t_comp:9.2f}" if t_comp is not None else f"{'':9s}"
        print(
            f"{name:31s} {ev['mean_deg']:6.3f} {ev['median_deg']:6.3f} {costs[name]:15.10f}"
            f" {s_cost} {t_run:7.2f} {comp}"
        )
    print(steps)
    if shonan is not None:
        ours, best = costs["so3jax chordal init + GN"], costs["gtsam ShonanAveraging3"]
        print(f"relative chordal-cost gap (so3jax - Shonan) / Shonan: {(ours - best) / best:+.2e}")
        print(
            f"speed-up over Shonan (solve, compile apart): {rows[-1][2] / rows[1][2]:.1f}x wall,"
            f" {cpu_s / cpu:.1f}x CPU time ({cpu_s:.2f} s / {cpu:.2f} s)"
        )


def scaling(sizes) -> None:
    print("\nscaling: synthetic graphs, mean degree 10, 5 deg noise, geodesic cost, float64")
    print(
        f"{'nodes':>8s} {'edges':>8s} {'solve s':>8s} {'CPU s':>7s} {'compile s':>9s} {'CG':>5s} "
        f"{'GN':>8s} {'median err':>10s} {'XLA MB':>8s} {'peak RSS MB':>11s}"
    )
    for n in sizes:
        data = ra.synthetic_graph(n, degree=10, noise_deg=5.0, seed=n)
        args = (data["edges"], data["R_rel"], n)
        (R, info), t_first = timed(ra.average_rotations, *args)
        (R, info), t, cpu = timed_cpu(ra.average_rotations, *args)
        err = ra.evaluate(R, data["R_true"])
        # Buffers XLA allocates for the two compiled stages (arguments, outputs, temporaries).
        e, Rr = jnp.asarray(data["edges"]), jnp.asarray(data["R_rel"])
        w = jnp.ones(len(data["edges"]))
        c1 = ra._chordal_init.lower(e, Rr, w, n, 1e-10, 0.0, 2000).compile().memory_analysis()
        free = jnp.arange(1, n)
        c2 = (
            ra._refine_solve.lower(R, e, Rr, w, free, "geodesic", 1e-8, 1e-8, 20, 1e-6, 0.0, 2000)
            .compile()
            .memory_analysis()
        )
        mb = max(
            (c.argument_size_in_bytes + c.output_size_in_bytes + c.temp_size_in_bytes) / 2**20
            for c in (c1, c2)
        )
        print(
            f"{n:8d} {len(data['edges']):8d} {t:8.2f} {cpu:7.2f} {t_first - t:9.2f} "
            f"{info['cg_steps']:5d} "
            f"{str(info['steps']):>8s} {err['median_deg']:10.3f} {mb:8.1f} {peak_rss_mb():11.0f}"
        )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="no Shonan; sizes 1e3 and 1e4")
    args = parser.parse_args()
    sphere2500(run_shonan=not args.quick)
    scaling([1_000, 10_000] if args.quick else [1_000, 10_000, 100_000])


if __name__ == "__main__":
    main()
