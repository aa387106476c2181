"""Benchmark: batched, jit-compiled pose fitting against scipy and the closed form.

1000 rigid 3D-3D problems of 100 points (noise 0.01, starts 90 degrees away), float64:

- ``fit_rigid`` of examples/pose_fitting.py, one jit-compiled call over the batch
  (compile time reported apart from the steady-state time);
- ``scipy.optimize.least_squares`` on the same residual R(x) p + t - q, x = (rotation
  vector, t), in a Python loop, from the same starts (default trf, 2-point Jacobian);
- the closed form, ``so3jax.umeyama(..., with_scale=False)``, jit-compiled;
- the same solver without re-centring (one long Levenberg-Marquardt solve in
  w around the start), from 179 degrees: what the re-centring buys.

Accuracy is the angle to the closed form (max over the batch). Wall and CPU time are
both reported; the machine may be shared, so compare ratios from one run.

Measured on the project's 2-core x86-64 CPU machine (shared with other work), jax
0.10.2, optimistix 0.1.0, four runs: fit_rigid 0.2-0.33 ms of CPU per problem (8
Levenberg-Marquardt steps median, max 9, 3 re-centrings, 100% converged, max 7e-12
degrees from the closed form); scipy 2.3-4 ms per problem (1.4e-7 degrees); ratio
7-17x (the last run: 11x in CPU time, 17x in wall time), short of a 20x target: the
steps are few, but each costs ~20-30 us per problem in optimistix's machinery
(linearise, materialise the Jacobian, trust region). The closed form is 20-30x faster
than fit_rigid. From 179 degrees: re-centred 100% within 1e-6 degrees (20 steps
median); without re-centring 0% after 300 steps.

Run:
``python benchmarks/bench_pose_fitting.py [--problems 1000] [--points 100] [--scipy 1000]``.
"""

from __future__ import annotations

import argparse
import functools
import importlib.util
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


def _load_example():
    path = Path(__file__).resolve().parents[1] / "examples" / "pose_fitting.py"
    spec = importlib.util.spec_from_file_location("pose_fitting", path)
    module = importlib.util.module_from_spec(spec)
    sys.modules["pose_fitting"] = module
    spec.loader.exec_module(module)
    return module


pf = _load_example()


def _timed(fn, *args, repeat: int = 3):
    """(output, first call seconds, best of ``repeat`` later calls as (wall, CPU) seconds).

    CPU time (this process, all threads) is reported beside wall time: on a shared
    machine wall time depends on the load, CPU time much less."""
    start = time.perf_counter()
    out = jax.block_until_ready(fn(*args))
    first = time.perf_counter() - start
    best = (np.inf, np.inf)
    for _ in range(repeat):
        start, cpu = time.perf_counter(), time.process_time()
        out = jax.block_until_ready(fn(*args))
        best = min(best, (time.perf_counter() - start, time.process_time() - cpu))
    return out, first, best


def _scipy_fit(P, Q, R0, t0):
    def residual(x):
        return (P @ Rotation.from_rotvec(x[:3]).as_matrix().T + x[3:] - Q).ravel()

    x0 = np.concatenate([Rotation.from_matrix(R0).as_rotvec(), t0])
    x = least_squares(residual, x0).x
    return Rotation.from_rotvec(x[:3]).as_matrix()


def _angle_deg(R1, R2):
    return np.degrees(np.asarray(so3.distance(jnp.asarray(R1), jnp.asarray(R2))))


def main(problems: int = 1000, points: int = 100, scipy_problems: int = 1000) -> dict:
    rng = np.random.default_rng(0)
    d = pf.make_rigid_problems(rng, problems, points, noise=0.01)
    P, Q = d["P"], d["Q"]
    R0 = pf.rotate_about_axis(rng, d["R"], 90.0)
    t0 = Q.mean(1) - np.einsum("bij,bj->bi", R0, P.mean(1))
    print(f"{problems} rigid 3D-3D problems of {points} points, float64, start 90 deg away")
    print(f"jax {jax.__version__}, devices {jax.devices()}")

    closed = jax.jit(lambda P, Q: so3.umeyama(Q, P, with_scale=False)[1])
    R_closed, c_first, (c_time, c_cpu) = _timed(closed, P, Q)

    fit = jax.jit(pf.fit_rigid)
    (R, t, info), f_first, (f_time, f_cpu) = _timed(fit, P, Q, R0, t0)
    fit_err = _angle_deg(R, R_closed).max()

    m = min(scipy_problems, problems)
    start, cpu = time.perf_counter(), time.process_time()
    R_scipy = np.stack([_scipy_fit(P[b], Q[b], R0[b], t0[b]) for b in range(m)])
    s_time, s_cpu = time.perf_counter() - start, time.process_time() - cpu
    scipy_err = _angle_deg(R_scipy, np.asarray(R_closed)[:m]).max()

    rows = [
        ("so3jax fit_rigid (jit, batched)", f_time / problems, f_cpu / problems, fit_err, problems),
        ("scipy least_squares (loop)", s_time / m, s_cpu / m, scipy_err, m),
        ("closed form umeyama (jit, batched)", c_time / problems, c_cpu / problems, 0.0, problems),
    ]
    print(f"\n{'method':36s} {'wall/problem':>12s} {'CPU/problem':>12s}  max angle to closed form")
    for name, sec, cpu_sec, err, count in rows:
        print(
            f"{name:36s} {sec * 1e6:9.1f} us {cpu_sec * 1e6:9.1f} us  {err:9.1e} deg"
            f"  ({count} problems)"
        )
    print(
        f"\nfit_rigid: batch {f_time:.3f} s steady state, compile (first call minus "
        f"steady) {f_first - f_time:.2f} s; {np.mean(info.success):.1%} converged, "
        f"LM steps median {np.median(info.steps):.0f} max {np.max(info.steps)}, "
        f"re-centrings median {np.median(info.recentres):.0f} max {np.max(info.recentres)}"
    )
    print(f"umeyama: batch {c_time * 1e3:.2f} ms, compile {c_first - c_time:.2f} s")
    ratio = rows[1][1] / rows[0][1]
    ratio_cpu = rows[1][2] / rows[0][2]
    print(
        f"per problem: fit_rigid {ratio:.1f}x (wall) / {ratio_cpu:.1f}x (CPU) faster than "
        f"scipy; the closed form {rows[0][2] / rows[2][2]:.0f}x (CPU) faster than fit_rigid"
    )

    # What the re-centring buys: one long LM solve in w around the start, from 179 degrees.
    R179 = pf.rotate_about_axis(rng, d["R"], 179.0)
    t179 = Q.mean(1) - np.einsum("bij,bj->bi", R179, P.mean(1))
    k = min(problems, 200)
    ablation = []
    for label, kwargs in [
        ("re-centred (default)", {}),
        ("no re-centring, 1 solve <= 300 steps", {"max_outer": 1, "max_steps": 300}),
    ]:
        f = jax.jit(functools.partial(pf.fit_rigid, **kwargs))
        (Rk, _, ik), _, (tk, _) = _timed(f, P[:k], Q[:k], R179[:k], t179[:k], repeat=1)
        e = _angle_deg(Rk, np.asarray(R_closed)[:k])
        ablation.append(
            (label, np.mean(e < 1e-6), np.median(ik.steps), np.max(ik.steps), e.max(), tk)
        )
    print(f"\nfrom 179 deg, {k} problems: share within 1e-6 deg of the closed form,")
    print("LM steps median and max, worst error, batch time:")
    for label, frac, med, mx, worst, tk in ablation:
        print(f"  {label:38s} {frac:6.1%}  {med:5.0f} {mx:5d}  {worst:9.1e} deg  {tk:.3f} s")
    return {
        "ratio_scipy": ratio,
        "ratio_scipy_cpu": ratio_cpu,
        "fit_err_deg": fit_err,
        "scipy_err_deg": scipy_err,
    }


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--problems", type=int, default=1000)
    parser.add_argument("--points", type=int, default=100)
    parser.add_argument("--scipy", type=int, default=1000, help="problems solved by scipy")
    parser.add_argument("--quick", action="store_true", help="16 small problems: checks it runs")
    parser.add_argument("--json", type=str, default=None, help="write the figures to this file")
    a = parser.parse_args()
    if a.quick:
        a.problems, a.points, a.scipy = 16, 20, 16
    figures = main(a.problems, a.points, a.scipy)
    if a.json:
        import json

        with open(a.json, "w") as f:
            json.dump({k: float(v) for k, v in figures.items()}, f, indent=2)
