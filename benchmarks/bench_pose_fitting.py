"""Benchmark: batched pose fitting (so3jax.fitting) against scipy, the closed form and a bound.

Problems (``so3jax.fitting.synthetic_*_problems``): PnP with 50 and 200 points (1 px
noise, f = 500 px, starts 30 degrees away, turned about the cloud's centroid) and 3D-3D
with 100 points (noise 0.01, starts 90 degrees away); float32 and float64; batches of
1, 100 and 10,000 problems. Per-problem wall time of:

- so3jax: ``fit_camera_pose`` / ``fit_rigid``, one compiled call per batch (compile
  time measured apart, from ``jax.jit(...).lower(...).compile()``);
- the bound: a hand-written, fixed-iteration batched Gauss-Newton in plain JAX with
  the same closed-form normal equations (``fitting.rigid_normal_equations``,
  ``Reprojection.normal_equations``) and a 6x6 Cholesky solve, as many iterations as
  so3jax's slowest problem took: the arithmetic of the job without the solver's step
  control, stopping tests and bookkeeping;
- scipy.optimize.least_squares (method "lm", float64, a Python loop over problems) on
  the same residual with x = (rotation vector, t), with its 2-point Jacobian and with
  an analytic one (the strongest scipy a user would write); its per-problem time does
  not depend on the batch, so it is measured on the first ``--scipy`` problems;
- 3D-3D only: the closed form, ``so3jax.umeyama(..., with_scale=False)``, jitted.

Accuracy: the largest angle to a float64 reference over the problems scipy also
solves: Kabsch in NumPy for 3D-3D, scipy least_squares started at the truth with
tolerances 1e-15 for PnP.

Run: ``python benchmarks/bench_pose_fitting.py [--quick] [--json out.json]``.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import jax

jax.config.update("jax_enable_x64", True)

import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402
from scipy.optimize import least_squares  # noqa: E402
from scipy.spatial.transform import Rotation  # noqa: E402

import so3jax as so3  # noqa: E402
from so3jax import fitting  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import fmt_ratio, fmt_time, machine_info, machine_line, markdown_table, write_json  # noqa: E402

K = np.array([500.0, 500.0, 320.0, 240.0])


def best_time(fn, args, repeats: int) -> float:
    """Best wall time of ``repeats`` calls (after one warm-up call)."""
    jax.block_until_ready(fn(*args))
    best = np.inf
    for _ in range(repeats):
        start = time.perf_counter()
        jax.block_until_ready(fn(*args))
        best = min(best, time.perf_counter() - start)
    return best


def compiled(fn, args):
    start = time.perf_counter()
    exe = jax.jit(fn).lower(*args).compile()
    return exe, time.perf_counter() - start


# ---------------------------------------------------------------------------
# Problems and the float64 references
# ---------------------------------------------------------------------------


def problems(kind: str, n: int, batch: int, seed: int = 0) -> dict:
    rng = np.random.default_rng(seed)
    if kind == "pnp":
        d = fitting.synthetic_pnp_problems(rng, batch, n, noise_px=1.0, intrinsics=tuple(K))
        R0, t0 = fitting.start_about_centroid(rng, d.X, d.R, d.t, 30.0)
        return {"X": d.X, "uv": d.uv, "R": d.R, "t": d.t, "R0": R0, "t0": t0}
    d = fitting.synthetic_rigid_problems(rng, batch, n, noise=0.01)
    R0 = fitting.rotate_about_axis(rng, d.R, 90.0)
    t0 = d.Q.mean(1) - np.einsum("bij,bj->bi", R0, d.P.mean(1))
    return {"X": d.P, "uv": d.Q, "R": d.R, "t": d.t, "R0": R0, "t0": t0}


def kabsch(P: np.ndarray, Q: np.ndarray) -> np.ndarray:
    Pc, Qc = P - P.mean(-2, keepdims=True), Q - Q.mean(-2, keepdims=True)
    U, _, Vt = np.linalg.svd(np.einsum("...ni,...nj->...ij", Qc, Pc))
    D = np.ones(U.shape[:-1])
    D[..., 2] = np.sign(np.linalg.det(U @ Vt))
    return (U * D[..., None, :]) @ Vt


# ---------------------------------------------------------------------------
# scipy contenders (float64, looped)
# ---------------------------------------------------------------------------


def _hat(v: np.ndarray) -> np.ndarray:
    return np.array([[0, -v[2], v[1]], [v[2], 0, -v[0]], [-v[1], v[0], 0]])


def _left_jacobian(x: np.ndarray) -> np.ndarray:
    """J_l(x) = I + (1 - cos t)/t^2 [x] + (t - sin t)/t^3 [x]^2 (series below 1e-4)."""
    t = np.linalg.norm(x)
    X = _hat(x)
    if t < 1e-4:
        return np.eye(3) + X / 2 + X @ X / 6
    return np.eye(3) + (1 - np.cos(t)) / t**2 * X + (t - np.sin(t)) / t**3 * X @ X


def _residual(kind, X, uv):
    def f(x):
        P = X @ Rotation.from_rotvec(x[:3]).as_matrix().T + x[3:]
        if kind == "rigid":
            return (P - uv).ravel()
        return (P[:, :2] / P[:, 2:] * K[:2] + K[2:] - uv).ravel()

    return f


def _jacobian(kind, X):
    def jac(x):
        R = Rotation.from_rotvec(x[:3]).as_matrix()
        RX = X @ R.T
        # d(R(x) p)/dx = -[R p]x J_l(x); d/dt = I.
        J_rot = -np.stack([_hat(v) for v in RX]) @ _left_jacobian(x[:3])
        J = np.concatenate([J_rot, np.broadcast_to(np.eye(3), J_rot.shape)], axis=-1)
        if kind == "rigid":
            return J.reshape(-1, 6)
        P = RX + x[3:]
        z = P[:, 2]
        D = np.zeros((len(P), 2, 3))
        D[:, 0, 0], D[:, 0, 2] = K[0] / z, -K[0] * P[:, 0] / z**2
        D[:, 1, 1], D[:, 1, 2] = K[1] / z, -K[1] * P[:, 1] / z**2
        return (D @ J).reshape(-1, 6)

    return jac


def scipy_fit(kind, X, uv, R0, t0, analytic: bool, tight: bool = False) -> np.ndarray:
    x0 = np.concatenate([Rotation.from_matrix(R0).as_rotvec(), t0])
    jac = _jacobian(kind, X) if analytic else "2-point"
    tol = {"xtol": 1e-15, "ftol": 1e-15, "gtol": 1e-15} if tight else {}
    x = least_squares(_residual(kind, X, uv), x0, jac=jac, method="lm", **tol).x
    return Rotation.from_rotvec(x[:3]).as_matrix()


def scipy_row(kind, d, count: int, analytic: bool) -> tuple[float, np.ndarray]:
    start = time.perf_counter()
    R = [
        scipy_fit(kind, d["X"][b], d["uv"][b], d["R0"][b], d["t0"][b], analytic)
        for b in range(count)
    ]
    return (time.perf_counter() - start) / count, np.stack(R)


def reference(kind, d, count: int) -> np.ndarray:
    if kind == "rigid":
        return kabsch(d["X"][:count], d["uv"][:count])
    return np.stack(
        [
            scipy_fit(kind, d["X"][b], d["uv"][b], d["R"][b], d["t"][b], True, True)
            for b in range(count)
        ]
    )


# ---------------------------------------------------------------------------
# so3jax and the bound
# ---------------------------------------------------------------------------


def so3jax_fit(kind):
    if kind == "rigid":
        return lambda X, uv, R0, t0: fitting.fit_rigid(X, uv, R0, t0)
    intrinsics = jnp.asarray(K)

    def fit(X, uv, R0, t0):
        return fitting.fit_camera_pose(X, uv, fitting.pinhole, intrinsics.astype(X.dtype), R0, t0)

    return fit


def gauss_newton_bound(kind, iterations: int):
    """Fixed-iteration batched Gauss-Newton with the library's closed-form normal equations."""
    loss = fitting.RobustLoss()
    reprojection = fitting.Reprojection(fitting.pinhole)

    def normal_equations(R, t, X, uv):
        if kind == "rigid":
            return fitting.rigid_normal_equations((R, t), (X, uv), loss)
        return reprojection.normal_equations((R, t), (X, uv, jnp.asarray(K, X.dtype)), loss)

    def solve(X, uv, R0, t0):
        def step(_, pose):
            R, t = pose
            _, g, H = jax.vmap(normal_equations)(R, t, X, uv)
            delta = -jax.scipy.linalg.cho_solve(jax.scipy.linalg.cho_factor(H), g[..., None])[
                ..., 0
            ]
            return so3.lplus(R, delta[:, :3]), t + delta[:, 3:]

        return jax.lax.fori_loop(0, iterations, step, (R0, t0))

    return solve


def closed_form(X, uv, R0, t0):
    return so3.umeyama(uv, X, with_scale=False)[1]


def degrees(R1, R2) -> float:
    R1, R2 = np.asarray(R1, np.float64), np.asarray(R2, np.float64)
    return float(np.degrees(np.asarray(so3.distance(jnp.asarray(R1), jnp.asarray(R2)))).max())


def run_case(kind, n, batches, scipy_count, repeats) -> list[dict]:
    d = problems(kind, n, max(batches))
    count = min(scipy_count, max(batches))
    R_ref = reference(kind, d, count)
    scipy_2pt, R_2pt = scipy_row(kind, d, count, analytic=False)
    scipy_an, R_an = scipy_row(kind, d, count, analytic=True)
    rows = []
    for dtype in (np.float32, np.float64):
        for batch in batches:
            args = tuple(jnp.asarray(d[k][:batch], dtype) for k in ("X", "uv", "R0", "t0"))
            exe, compile_s = compiled(so3jax_fit(kind), args)
            fit = exe(*args)
            seconds = best_time(exe, args, repeats)
            steps = np.asarray(fit.steps)
            bound_exe, bound_compile = compiled(gauss_newton_bound(kind, int(steps.max())), args)
            bound_s = best_time(bound_exe, args, repeats)
            m = min(batch, count)
            row = {
                "kind": kind, "points": n, "dtype": np.dtype(dtype).name, "batch": batch,
                "so3jax_s": seconds / batch, "compile_s": compile_s,
                "success": float(np.mean(np.asarray(fit.success))),
                "steps_median": float(np.median(steps)), "steps_max": int(steps.max()),
                "so3jax_err_deg": degrees(fit.R[:m], R_ref[:m]),
                "bound_s": bound_s / batch, "bound_compile_s": bound_compile,
                "bound_err_deg": degrees(bound_exe(*args)[0][:m], R_ref[:m]),
                "scipy_2point_s": scipy_2pt, "scipy_analytic_s": scipy_an,
                "scipy_err_deg": max(degrees(R_2pt[:m], R_ref[:m]), degrees(R_an[:m], R_ref[:m])),
            }  # fmt: skip
            if kind == "rigid":
                closed_exe, _ = compiled(closed_form, args)
                row["closed_s"] = best_time(closed_exe, args, repeats) / batch
            rows.append(row)
            print(
                f"{kind} {n:3d} pts {row['dtype']} batch {batch:5d}: so3jax "
                f"{fmt_time(row['so3jax_s'])}/problem (compile {compile_s:.2f} s, steps "
                f"{row['steps_median']:.0f}/{row['steps_max']}, {row['success']:.0%} ok, "
                f"{row['so3jax_err_deg']:.1e} deg), bound {fmt_time(row['bound_s'])}, scipy "
                f"{fmt_time(scipy_2pt)} / analytic {fmt_time(scipy_an)}",
                flush=True,
            )
    return rows


def table(rows: list[dict]) -> str:
    header = [
        "problem", "dtype", "batch", "so3jax / problem", "iterations (median / max)",
        "compile", "bound / problem", "so3jax / bound", "scipy 2-point", "scipy analytic",
        "scipy / so3jax (2-point, analytic)", "closed form", "max error so3jax / scipy (deg)",
    ]  # fmt: skip
    body = []
    for r in rows:
        ratio_2pt = r["scipy_2point_s"] / r["so3jax_s"]
        ratio_an = r["scipy_analytic_s"] / r["so3jax_s"]
        body.append([
            f"{'PnP' if r['kind'] == 'pnp' else '3D-3D'}, {r['points']} points", r["dtype"],
            r["batch"], fmt_time(r["so3jax_s"]), f"{r['steps_median']:.0f} / {r['steps_max']}",
            f"{r['compile_s']:.2f} s", fmt_time(r["bound_s"]),
            fmt_ratio(r["so3jax_s"] / r["bound_s"]), fmt_time(r["scipy_2point_s"]),
            fmt_time(r["scipy_analytic_s"]), f"{fmt_ratio(ratio_2pt)}, {fmt_ratio(ratio_an)}",
            fmt_time(r.get("closed_s", float("nan"))),
            f"{r['so3jax_err_deg']:.1e} / {r['scipy_err_deg']:.1e}",
        ])  # fmt: skip
    return markdown_table(header, body)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="batches 1 and 8, 4 scipy problems")
    parser.add_argument("--scipy", type=int, default=100, help="problems solved by scipy")
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--json", type=str, default=None, help="write the rows to this file")
    a = parser.parse_args()
    batches = (1, 8) if a.quick else (1, 100, 10_000)
    cases = [("pnp", 12), ("rigid", 20)] if a.quick else [("pnp", 50), ("pnp", 200), ("rigid", 100)]
    scipy_count = 4 if a.quick else a.scipy
    repeats = 2 if a.quick else a.repeats
    info = machine_info()
    print(machine_line(info))
    rows = [row for kind, n in cases for row in run_case(kind, n, batches, scipy_count, repeats)]
    print()
    print(table(rows))
    if a.json:
        write_json(a.json, {"machine": info, "rows": rows})


if __name__ == "__main__":
    main()
