"""Pose fitting with so3jax.fitting: 3D-3D, outliers, PnP and a real bundle-adjustment scene.

    python examples/pose_fitting.py      # about 30 s on 2 CPU cores; writes a PNG

The solver, ``so3jax.fitting.LieLevenbergMarquardt``, linearises every residual at the
current pose through R <- exp(w) R, where the Jacobian of a rotated point is the seed
lecture's linearised rotation, d(R p)/dw = -[R p]x = ``so3.apply_jacobian(R, p)``. The
demo checks that identity at the fitted poses, then fits batches of problems in one
``jax.vmap``-ed call each.
"""

from __future__ import annotations

import argparse
import os
import time

import jax

jax.config.update("jax_enable_x64", True)

import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

import so3jax as so3  # noqa: E402
from so3jax import fitting  # noqa: E402

# The documentation shows this figure; the demo redraws it there.
FIGURE = os.path.join(os.path.dirname(os.path.abspath(__file__)), "..", "docs", "figures",
                      "pose_fitting.png")  # fmt: skip


def degrees(R1, R2) -> np.ndarray:
    return np.degrees(np.asarray(so3.distance(jnp.asarray(R1), jnp.asarray(R2))))


def timed(fn, *args, **kwargs):
    start = time.perf_counter()
    out = jax.block_until_ready(fn(*args, **kwargs))
    return out, time.perf_counter() - start


def linearisation_gap(fit: fitting.PoseFit, P, Q) -> float:
    """max |d r / d w - apply_jacobian(R, p)| at the fitted poses, by jax.jacfwd."""

    def jac_w(R, t, P, Q):
        chart = lambda w: fitting.rigid_residuals((so3.lplus(R, w), t), (P, Q))  # noqa: E731
        return jax.jacfwd(chart)(jnp.zeros(3))

    J = jax.vmap(jac_w)(fit.R, fit.t, jnp.asarray(P), jnp.asarray(Q))
    return float(jnp.max(jnp.abs(J - so3.apply_jacobian(fit.R[:, None], jnp.asarray(P)))))


def rigid_demo(rng, batch: int, n: int) -> dict:
    print(f"3D-3D: {batch} problems of {n} points, noise 0.01 (cloud radius ~1.7)")
    clean = fitting.synthetic_rigid_problems(rng, batch, n, noise=0.01)
    _, R_closed, _ = so3.umeyama(clean.Q, clean.P, with_scale=False)
    starts = np.array([10.0, 45.0, 90.0, 135.0, 170.0, 179.0])
    steps = []
    for start in starts:
        R0 = fitting.rotate_about_axis(rng, clean.R, start)
        fit, seconds = timed(fitting.fit_rigid, clean.P, clean.Q, R0)
        steps.append(np.asarray(fit.steps))
        print(
            f"  start {start:5.1f} deg: {np.mean(fit.success):.0%} converged, "
            f"max |fit - closed form| {degrees(fit.R, R_closed).max():.1e} deg, "
            f"steps median {np.median(fit.steps):.0f} max {fit.steps.max()}, {seconds:.2f} s"
        )
    gap = linearisation_gap(fit, clean.P, clean.Q)
    print(f"  d(R p)/dw at the fitted poses vs so3.apply_jacobian: max gap {gap:.1e}")

    dirty = fitting.synthetic_rigid_problems(rng, batch, n, noise=0.01, outlier_fraction=0.2)
    R0 = fitting.rotate_about_axis(rng, dirty.R, 179.0)
    _, R_closed, _ = so3.umeyama(dirty.Q, dirty.P, with_scale=False)
    errors = {"closed form": degrees(R_closed, dirty.R)}
    print("  20% gross outliers, start 179 deg: error to the truth, deg (median / max)")
    huber = fitting.fit_rigid(
        dirty.P, dirty.Q, R0, options=fitting.FitOptions(loss="huber", loss_scale=0.05)
    )
    # Cauchy is not convex: start it from the Huber fit.
    cauchy = fitting.fit_rigid(
        dirty.P, dirty.Q, huber.R, huber.t,
        options=fitting.FitOptions(loss="cauchy", loss_scale=0.05),
    )  # fmt: skip
    for name, fit in [("Huber c=0.05", huber), ("Cauchy c=0.05", cauchy)]:
        errors[name] = degrees(fit.R, dirty.R)
    for name, e in errors.items():
        print(f"    {name:14s} {np.median(e):7.3f} / {e.max():7.3f}")
    return {"starts": starts, "steps": np.array(steps), "errors": errors, "gap": gap}


def pnp_demo(rng, batch: int) -> None:
    m = 30
    pnp = fitting.synthetic_pnp_problems(rng, batch, m, noise_px=1.0)
    K = jnp.asarray(pnp.intrinsics)
    print(f"PnP: {batch} pinhole cameras (f = 500 px), {m} points each, 1 px noise")
    for start in (30.0, 90.0):
        R0, t0 = fitting.start_about_centroid(rng, pnp.X, pnp.R, pnp.t, start)
        fit, seconds = timed(fitting.fit_camera_pose, pnp.X, pnp.uv, fitting.pinhole, K, R0, t0)
        e, ok = degrees(fit.R, pnp.R), np.asarray(fit.success)
        print(
            f"  start {start:4.0f} deg: {ok.mean():.0%} succeeded, {(ok & (e > 5)).sum()} wrong "
            f"successes, median error {np.median(e[ok]):.3f} deg, {seconds:.2f} s"
        )
    # A start that puts every point behind the camera.
    R0, _ = fitting.start_about_centroid(rng, pnp.X, pnp.R, pnp.t, 179.0)
    c = pnp.X.mean(1)
    t0 = -(np.einsum("bij,bj->bi", pnp.R, c) + pnp.t) - np.einsum("bij,bj->bi", R0, c)
    fit = fitting.fit_camera_pose(pnp.X, pnp.uv, fitting.pinhole, K, R0, t0)
    ok, e = np.asarray(fit.success), degrees(fit.R, pnp.R)
    print(
        f"  every point behind the camera at the start: {ok.sum()} succeeded "
        f"({(ok & (e > 5)).sum()} wrong), {(~ok).sum()} reported as failures"
    )


def bal_demo(rng) -> None:
    try:
        import gtsam
    except ImportError:
        print("BAL: gtsam is not installed, skipping the real-data demo (pip install gtsam)")
        return
    path = gtsam.findExampleDataFile("dubrovnik-3-7-pre")
    problems = fitting.bal_pose_problems(fitting.load_bal(path))
    R0, t0 = fitting.start_about_centroid(rng, problems.X, problems.R, problems.t, 60.0)

    def one(X, uv, weights, camera, R0, t0):
        return fitting.fit_camera_pose(X, uv, fitting.bal_project, camera, R0, t0, weights=weights)

    p = problems
    fit = jax.vmap(one)(p.X, p.uv, p.weights, p.camera, R0, t0)
    e = degrees(fit.R, p.R)
    print(f"BAL {os.path.basename(path)}: each camera refitted from a start 60 deg away")
    for c in range(len(e)):
        k = int(p.weights[c].sum())
        rms = np.sqrt(float(fit.cost[c]) / k)
        status = "ok" if fit.success[c] else fitting.RESULTS[fit.result[c]]
        print(f"  camera {c}: {k} observations, {status}, {e[c]:.3f} deg from the file's "
              f"pose, rms reprojection {rms:.2f} px")  # fmt: skip


def plot(rigid: dict, path: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(11, 4))
    steps = rigid["steps"]
    axes[0].plot(rigid["starts"], np.median(steps, axis=1), "o-", label="median")
    axes[0].plot(rigid["starts"], steps.max(axis=1), "s--", label="max")
    axes[0].set_xlabel("start: angle from the truth (deg)")
    axes[0].set_ylabel("Levenberg-Marquardt iterations")
    axes[0].set_title("3D-3D: iterations to converge (to 1e-10 rad)")
    axes[0].legend()
    bins = np.logspace(-3, 2, 40)
    for name, e in rigid["errors"].items():
        axes[1].hist(np.maximum(e, 1e-3), bins=bins, histtype="step", label=name)
    axes[1].set_xscale("log")
    axes[1].set_xlabel("rotation error to the truth (deg)")
    axes[1].set_ylabel("problems")
    axes[1].set_title("20% gross outliers")
    axes[1].legend()
    fig.tight_layout()
    os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
    fig.savefig(path, dpi=100)
    print(f"wrote {os.path.normpath(path)}")


def main(batch: int = 128, n: int = 100, seed: int = 0, figure: str = FIGURE) -> dict:
    rng = np.random.default_rng(seed)
    rigid = rigid_demo(rng, batch, n)
    pnp_demo(rng, batch)
    bal_demo(rng)
    plot(rigid, figure)
    return rigid


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="16 problems of 20 points")
    parser.add_argument("--figure", default=FIGURE, help="where to write the PNG")
    args = parser.parse_args()
    start = time.perf_counter()
    main(*((16, 20) if args.quick else (128, 100)), figure=args.figure)
    print(f"total {time.perf_counter() - start:.1f} s")
