"""Rotation averaging with so3jax.averaging: sphere2500 against gtsam, and a graph with outliers.

    python examples/rotation_averaging.py      # about 30 s on 2 CPU cores; writes a PNG

sphere2500 (from the gtsam wheel) is a pose graph with noisy relative rotations and a
known ground truth; the synthetic graph has 20% of its edges replaced by random
rotations, which least squares cannot survive and the robust losses can.
"""

from __future__ import annotations

import argparse
import os
import time

import jax

jax.config.update("jax_enable_x64", True)

import numpy as np  # noqa: E402

from so3jax import averaging  # noqa: E402

# The documentation shows this figure; the demo redraws it there.
FIGURE = os.path.join(os.path.dirname(os.path.abspath(__file__)), "..", "docs", "figures",
                      "rotation_averaging.png")  # fmt: skip


def timed(fn, *args, **kwargs):
    start = time.perf_counter()
    out = jax.block_until_ready(fn(*args, **kwargs))
    return out, time.perf_counter() - start


def gtsam_chordal(gtsam, path: str) -> np.ndarray:
    """gtsam ``InitializePose3.computeOrientationsChordal`` with a prior on node 0."""
    graph, _ = gtsam.readG2o(path, True)
    noise = gtsam.noiseModel.Isotropic.Sigma(6, 1e-6)
    graph.add(gtsam.PriorFactorPose3(0, gtsam.Pose3(), noise))
    values = gtsam.InitializePose3.computeOrientationsChordal(
        gtsam.InitializePose3.buildPose3graph(graph)
    )
    return np.stack([values.atRot3(k).matrix() for k in sorted(values.keys())])


def sphere2500(ax) -> None:
    try:
        import gtsam
    except ImportError:
        print("gtsam is not installed: skipping sphere2500 (pip install gtsam)")
        ax.set_title("sphere2500: gtsam not installed")
        return
    path = gtsam.findExampleDataFile("sphere2500.txt")
    graph = averaging.load_pose_graph(path)
    truth = averaging.load_pose_graph(gtsam.findExampleDataFile("sphere2500_groundtruth.txt"))
    R_gt = averaging.chain_rotations(truth.edges, truth.R_rel, truth.num_nodes)
    print(f"sphere2500: {graph.num_nodes} poses, {len(graph.edges)} edges")
    options = averaging.AveragingOptions(cost="chordal", loss=None)
    args = (graph.edges, graph.R_rel, graph.num_nodes)
    _, first = timed(averaging.average_rotations, *args, options=options)
    sol, seconds = timed(averaging.average_rotations, *args, options=options)
    start = time.perf_counter()
    R_gtsam = gtsam_chordal(gtsam, path)
    t_gtsam = time.perf_counter() - start
    robust, robust_s = timed(averaging.average_rotations, *args)
    rows = [
        ("so3jax chordal initialisation", averaging.evaluate(sol.R_init, R_gt), ""),
        ("so3jax least squares (chordal)", averaging.evaluate(sol.R, R_gt),
         f"cost {float(sol.chordal_cost):.4f}, {seconds:.2f} s (compile {first - seconds:.1f} s)"),
        ("so3jax default (robust)", averaging.evaluate(robust.R, R_gt),
         f"{int(np.sum(robust.outliers))} edges flagged, {robust_s:.2f} s with compile"),
        ("gtsam InitializePose3", averaging.evaluate(R_gtsam, R_gt), f"{t_gtsam:.2f} s"),
    ]  # fmt: skip
    print("  errors to ground truth after L1-median alignment, deg (mean / median)")
    for name, ev, extra in rows:
        print(f"  {name:30s} {ev.mean_deg:.3f} / {ev.median_deg:.3f}   {extra}")
    bins = np.linspace(0, max(rows[1][1].max_deg, rows[2][1].max_deg), 40)
    ax.hist(rows[2][1].errors_deg, bins, alpha=0.6, label="gtsam chordal")
    ax.hist(rows[1][1].errors_deg, bins, alpha=0.6, label="so3jax refined")
    ax.set_xlabel("error to ground truth (deg)")
    ax.set_ylabel("poses")
    ax.set_title("sphere2500")
    ax.legend()


def outliers(ax, n: int) -> None:
    data = averaging.random_geometric_graph(
        n, degree=10, noise_deg=5.0, outlier_fraction=0.2, seed=1
    )
    n = data.R_true.shape[0]
    print(f"random geometric graph: {n} nodes, mean degree 10, 5 deg noise, 20% outlier edges")
    for label, options in [
        ("least squares", averaging.AveragingOptions(loss=None)),
        ("default (robust)", averaging.AveragingOptions()),
    ]:
        sol, seconds = timed(averaging.average_rotations, data.edges, data.R_rel, n,
                             options=options)  # fmt: skip
        ev = averaging.evaluate(sol.R, data.R_true)
        flagged = np.asarray(sol.outliers)
        recall = (flagged & data.outlier).sum() / data.outlier.sum()
        print(
            f"  {label:24s} {ev.mean_deg:7.3f} / {ev.median_deg:6.3f} deg, "
            f"{int(sol.iterations)} iterations, {seconds:.2f} s with compile; "
            f"flagged {flagged.sum()} edges ({recall:.0%} of the outliers)"
        )
        history = np.asarray(sol.history)
        ax.semilogy(history[np.isfinite(history)], "o-", ms=3, label=label)
    ax.set_xlabel("iteration (0: chordal initialisation)")
    ax.set_ylabel("objective of the current stage")
    ax.set_title("random geometric graph, 20% outliers")
    ax.legend()


def main(n: int = 300, figure: str = FIGURE) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(11, 4))
    sphere2500(axes[0])
    outliers(axes[1], n)
    fig.tight_layout()
    os.makedirs(os.path.dirname(os.path.abspath(figure)), exist_ok=True)
    fig.savefig(figure, dpi=110)
    print(f"wrote {os.path.normpath(figure)}")


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="a synthetic graph of 60 nodes")
    parser.add_argument("--figure", default=FIGURE, help="where to write the PNG")
    args = parser.parse_args()
    main(60 if args.quick else 300, args.figure)
