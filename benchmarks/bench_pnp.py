"""Camera pose from 2D-3D matches (PnP) without a start: so3jax against OpenCV and PoseLib.

Problems (NumPy float64 ground truth, pinhole K = (500, 500, 320, 240), 640 x 480
image, 1 px Gaussian noise): *general* scenes are ``fitting.synthetic_pnp_problems``
(points uniform in a 2 x 2 x 2 box at depth 4 to 6); *planar* scenes are
``fitting.synthetic_planar_pnp_problems`` (points uniform on a 2 x 2 square whose centre
is at depth 5 to 6, within 0.2 of the optical axis, and whose normal is tilted up to 60
degrees from it, all inside the image). The
pose is Haar-random, t ~ N(0, I). Outliers: exactly round(fraction n) matches per
problem replaced by uniform random pixels in the image.

Contenders, all without an initial guess:

- OpenCV ``cv2.solvePnP`` with ``SOLVEPNP_SQPNP``, ``SOLVEPNP_EPNP`` and
  ``SOLVEPNP_ITERATIVE`` (its own DLT / homography start, then LM), and, with outliers,
  ``cv2.solvePnPRansac`` (EPnP samples, ITERATIVE on the inliers; threshold 4 px,
  confidence 0.999, at most 10,000 iterations);
- PoseLib ``estimate_absolute_pose`` (LO-RANSAC with P3P, then bundle adjustment with
  its default Cauchy loss; threshold 4 px, at most 10,000 iterations, its other
  defaults), on every configuration;
- so3jax: ``fitting.fit_camera_pose`` from its default start, ``fitting.solve_pnp``
  alone (on normalised coordinates, the conversion from pixels timed with it) and, with
  outliers, ``fitting.ransac_camera_pose`` (threshold 4 px), each in float32 and
  float64, one jitted call per batch; and ``fit_camera_pose`` with the noise level and
  tolerance stated, ``FitOptions(noise=1.0, max_rotation_error=5 degrees)`` (a
  converged fit whose robust RMS residual exceeds 3 px, or whose rotation the data do
  not fix within 5 degrees at 4 standard deviations, is not a success), float64 only.

Configurations: general and planar scenes with 4, 6, 8, 20 and 100 points and no
outliers; with 8, 20 and 100 points also 30%, 50% and 80% outliers (4 or 6 points with
outliers leave at most 4 inliers). so3jax runs each at batch 100 in float32 and float64;
batch 1 and 10,000 on two of them: general scene, 20 points, no outliers
(``fit_camera_pose`` and ``solve_pnp``, float32 and float64, and ``fit_camera_pose``
with the stated noise and tolerance, float64) and 30% outliers
(``ransac_camera_pose``, float64); and ``ransac_camera_pose`` at batch 1,000 on 20 and
100 points with 80% outliers (float64), where the problems need the most rounds. A
reference row per configuration, not a contender: OpenCV's LM (``SOLVEPNP_ITERATIVE``)
started at the truth on the inliers alone, the error the data allow (a planar target
with few points is ambiguous at 1 px noise).

Timing: so3jax is lowered and compiled once per contender, shape and dtype (compile time
reported apart, on the first configuration that needs it), called once to warm up, then
the best of ``--repeats`` calls (of one more when the warm-up took over 2 s), each followed
by ``block_until_ready``, divided by the batch. The peers are looped in Python, float64,
one problem at a time, on the first ``--peers`` problems of each configuration (the
same problems as the first of so3jax's batch; fewer if a contender runs past
``--peer-budget`` seconds: the ``problems`` column), and timed per problem on that loop.

Accuracy: rotation error = geodesic angle to the truth (degrees), translation error =
|t - t_true| (scene units: the box is 2 wide, at depth 5), over all problems a
contender was given (no pose returned counts as 180 degrees, inf). Wrong success: the
contender said it succeeded while its rotation is more than 5 degrees off (OpenCV:
``solvePnP`` returned True; PoseLib: at least 6 inliers in its info dict; so3jax:
``fit.success``; ``solve_pnp`` reports no status). Ratio: so3jax time / that of the
fastest peer of the same kind on the configuration: RANSAC (``solvePnPRansac``, PoseLib)
for ``ransac_camera_pose``, the ``solvePnP`` variants for the others.

Census: every kind above (scene, points, outlier rate) once more with ``--census``
problems (10,000 by default), so3jax only, float64, one batch: ``fit_camera_pose``
without outliers, ``ransac_camera_pose`` with them, each with default options and with
the stated noise and tolerance; the count of wrong successes.

Run: ``python benchmarks/bench_pnp.py [--quick] [--json out.json]``; ``--quick`` (general
scene, 12 points, 0% and 30% outliers, batch 8, float64, 4 peer problems) leaves
``ransac_camera_pose`` out, whose compile alone takes about 25 s of CPU.
"""

from __future__ import annotations

import argparse
import importlib
import sys
import time
import zlib
from collections.abc import Callable
from pathlib import Path
from typing import Any, NamedTuple

import jax

jax.config.update("jax_enable_x64", True)

import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

from so3jax import fitting  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import fmt_ratio, fmt_time, machine_info, machine_line, markdown_table, write_json  # noqa: E402

try:
    from so3jax.fitting._pnp import solve_pnp
except ImportError as err:  # written alongside this benchmark
    solve_pnp, SOLVE_PNP_MISSING = None, str(err)
else:
    SOLVE_PNP_MISSING = ""
try:
    from so3jax.fitting._ransac import ransac_camera_pose
except ImportError as err:
    ransac_camera_pose, RANSAC_MISSING = None, str(err)
else:
    RANSAC_MISSING = ""


def _optional(name: str) -> Any:
    try:
        return importlib.import_module(name)
    except ImportError:  # a peer that is not installed: its rows are left out
        return None


cv2 = _optional("cv2")
poselib = _optional("poselib")

K = np.array([500.0, 500.0, 320.0, 240.0])
WIDTH, HEIGHT = 640, 480
THRESHOLD_PX = 4.0  # inlier threshold of every RANSAC: 1 px noise keeps 99.97% of inliers
PEER_ITERATIONS = 10_000
WRONG_DEG = 5.0
MISSING_DEG = 180.0
ORACLE = "oracle: OpenCV LM from the truth, inliers"


# ---------------------------------------------------------------------------
# Problems
# ---------------------------------------------------------------------------


def problems(scene: str, n: int, outliers: float, batch: int, seed: int) -> dict:
    rng = np.random.default_rng(seed)
    general = scene == "general"
    make = fitting.synthetic_pnp_problems if general else fitting.synthetic_planar_pnp_problems
    p = make(rng, batch, n, noise_px=0.0, intrinsics=tuple(K))
    d = {"X": p.X, "uv": p.uv, "R": p.R, "t": p.t}
    d["uv"] = d["uv"] + rng.normal(size=d["uv"].shape)
    m = int(round(outliers * n))
    inlier = np.ones((batch, n), bool)
    if m:
        idx = np.argsort(rng.random((batch, n)), axis=1)[:, :m]
        rows = np.arange(batch)[:, None]
        inlier[rows, idx] = False
        d["uv"][rows, idx] = rng.uniform([0, 0], [WIDTH, HEIGHT], size=(batch, m, 2))
    d["inlier"] = inlier
    return d


# ---------------------------------------------------------------------------
# Errors
# ---------------------------------------------------------------------------


def rotation_error_deg(R: np.ndarray, R_true: np.ndarray) -> np.ndarray:
    """Geodesic angle, 2 asin(|R - R_true|_F / sqrt 8): accurate at 0 and up to 180 degrees."""
    chord = np.linalg.norm(np.asarray(R, np.float64) - R_true, axis=(-2, -1)) / np.sqrt(8.0)
    err = np.degrees(2 * np.arcsin(np.clip(chord, 0.0, 1.0)))
    return np.where(np.isfinite(err), err, MISSING_DEG)


def summary(R, t, ok, d: dict, count: int) -> dict:
    """Median and 99th percentile rotation error, median translation error, success rates."""
    rot = rotation_error_deg(R, d["R"][:count])
    dt = np.linalg.norm(np.asarray(t, np.float64) - d["t"][:count], axis=-1)
    dt = np.where(np.isfinite(dt), dt, np.inf)
    out = {
        "problems": count,
        "rot_median_deg": float(np.median(rot)),
        "rot_p99_deg": float(np.percentile(rot, 99)),
        "t_median": float(np.median(dt)),
        "success_rate": None,
        "wrong_success_rate": None,
    }
    if ok is not None:
        ok = np.asarray(ok, bool)
        out["success_rate"] = float(np.mean(ok))
        out["wrong_success_rate"] = float(np.mean(ok & (rot > WRONG_DEG)))
    return out


# ---------------------------------------------------------------------------
# Peers (float64, one problem at a time)
# ---------------------------------------------------------------------------

K3 = np.array([[K[0], 0.0, K[2]], [0.0, K[1], K[3]], [0.0, 0.0, 1.0]])


def _cv2_pose(ok, rvec, tvec):
    if not ok or rvec is None:
        return np.full((3, 3), np.nan), np.full(3, np.nan), False
    return cv2.Rodrigues(rvec)[0], np.asarray(tvec, np.float64).ravel(), True


def _cv2_solver(flag: int) -> Callable:
    def solve(X, uv):
        try:
            ok, rvec, tvec = cv2.solvePnP(X, uv, K3, None, flags=flag)
        except cv2.error:  # e.g. ITERATIVE's DLT start needs 6 non-planar points
            return _cv2_pose(False, None, None)
        return _cv2_pose(ok, rvec, tvec)

    return solve


def _cv2_ransac(X, uv):
    try:
        ok, rvec, tvec, _ = cv2.solvePnPRansac(
            X, uv, K3, None, iterationsCount=PEER_ITERATIONS,
            reprojectionError=THRESHOLD_PX, confidence=0.999,
        )  # fmt: skip
    except cv2.error:
        return _cv2_pose(False, None, None)
    return _cv2_pose(ok, rvec, tvec)


POSELIB_CAMERA = {"model": "PINHOLE", "width": WIDTH, "height": HEIGHT, "params": list(K)}
POSELIB_RANSAC = {"max_reproj_error": THRESHOLD_PX, "max_iterations": PEER_ITERATIONS}


def _poselib(X, uv):
    pose, info = poselib.estimate_absolute_pose(uv, X, POSELIB_CAMERA, POSELIB_RANSAC, {})
    return np.asarray(pose.R), np.asarray(pose.t), info["num_inliers"] >= 6


def run_oracle(d: dict, count: int) -> dict:
    """OpenCV's LM (ITERATIVE) started at the truth, on the inliers only: the error the
    data allow, not a contender (no time, no ratio); no pose with fewer than 3 inliers."""
    Rs, ts = [], []
    for b in range(count):
        keep = d["inlier"][b]
        rvec = cv2.Rodrigues(d["R"][b])[0]
        try:
            ok, rvec, tvec = cv2.solvePnP(d["X"][b][keep], d["uv"][b][keep], K3, None,
                                          rvec.copy(), d["t"][b].copy(), useExtrinsicGuess=True,
                                          flags=cv2.SOLVEPNP_ITERATIVE)  # fmt: skip
        except cv2.error:  # fewer than 3 inliers: the data do not fix the pose
            ok, rvec, tvec = False, None, None
        R, t, _ = _cv2_pose(ok, rvec, tvec)
        Rs.append(R)
        ts.append(t)
    return summary(np.stack(Rs), np.stack(ts), None, d, count)


def peer_contenders(outliers: float) -> list[tuple[str, Callable]]:
    out = []
    if cv2 is not None:
        out += [
            ("OpenCV solvePnP SQPNP", _cv2_solver(cv2.SOLVEPNP_SQPNP)),
            ("OpenCV solvePnP EPNP", _cv2_solver(cv2.SOLVEPNP_EPNP)),
            ("OpenCV solvePnP ITERATIVE", _cv2_solver(cv2.SOLVEPNP_ITERATIVE)),
        ]
        if outliers > 0:
            out.append(("OpenCV solvePnPRansac", _cv2_ransac))
    if poselib is not None:
        out.append(("PoseLib estimate_absolute_pose", _poselib))
    return out


def run_peer(fn: Callable, d: dict, count: int, budget_s: float) -> dict:
    Rs, ts, oks = [], [], []
    start = time.perf_counter()
    for b in range(count):
        R, t, ok = fn(d["X"][b], d["uv"][b])
        Rs.append(R)
        ts.append(t)
        oks.append(ok)
        if time.perf_counter() - start > budget_s and b >= 9:
            break
    seconds = (time.perf_counter() - start) / len(Rs)
    return {"time_s": seconds, **summary(np.stack(Rs), np.stack(ts), oks, d, len(Rs))}


# ---------------------------------------------------------------------------
# so3jax (jitted, batched)
# ---------------------------------------------------------------------------


def _fit(key, X, uv):
    fit = fitting.fit_camera_pose(X, uv, fitting.pinhole, jnp.asarray(K, X.dtype))
    return fit.R, fit.t, fit.success, fit.steps


# The noise level and the tolerance a user who wants no wrong success states: the
# benchmark's own noise and wrong-success angle.
STATED = fitting.FitOptions(noise=1.0, max_rotation_error=float(np.radians(WRONG_DEG)))


def _fit_noise(key, X, uv):
    fit = fitting.fit_camera_pose(X, uv, fitting.pinhole, jnp.asarray(K, X.dtype), options=STATED)
    return fit.R, fit.t, fit.success, fit.steps


def _solve(key, X, uv):
    intrinsics = jnp.asarray(K, X.dtype)
    xy = (uv - intrinsics[2:][None, None, :]) / intrinsics[:2][None, None, :]
    R, t = solve_pnp(X, xy)  # pyright: ignore[reportOptionalCall]
    return R, t, None, None


def _ransac(key, X, uv):
    out = ransac_camera_pose(  # pyright: ignore[reportOptionalCall]
        key, X, uv, jnp.asarray(K, X.dtype), threshold=THRESHOLD_PX
    )
    return out.fit.R, out.fit.t, out.fit.success, out.hypotheses


def _ransac_noise(key, X, uv):
    out = ransac_camera_pose(  # pyright: ignore[reportOptionalCall]
        key, X, uv, jnp.asarray(K, X.dtype), threshold=THRESHOLD_PX, options=STATED
    )
    return out.fit.R, out.fit.t, out.fit.success, out.hypotheses


QUICK = ("so3jax fit_camera_pose", "so3jax solve_pnp")
NOISE = "so3jax fit_camera_pose noise=1px, 5 deg"
RANSAC_NOISE = "so3jax ransac_camera_pose noise=1px, 5 deg"
RANSAC = ("so3jax ransac_camera_pose",)


def so3jax_contenders(outliers: float, n: int) -> list[tuple[str, Callable | None, str, tuple]]:
    """(name, function or None, why it is missing, dtypes: () for all)."""
    out: list[tuple[str, Callable | None, str, tuple]] = [("so3jax fit_camera_pose", _fit, "", ())]
    out.append((NOISE, _fit_noise, "", (np.float64,)))
    out.append(("so3jax solve_pnp", _solve if solve_pnp else None, SOLVE_PNP_MISSING, ()))
    if outliers > 0:
        ransac = _ransac if ransac_camera_pose else None
        out.append(("so3jax ransac_camera_pose", ransac, RANSAC_MISSING, ()))
    return out


_COMPILED: dict[tuple, tuple[Callable, float]] = {}


def compiled(name: str, fn: Callable, args: tuple) -> tuple[Callable, float]:
    """One executable per contender, shape and dtype (shared by scenes and outlier rates)."""
    key = (name,) + tuple((a.shape, str(a.dtype)) for a in args)
    if key not in _COMPILED:
        start = time.perf_counter()
        exe = jax.jit(fn).lower(*args).compile()
        _COMPILED[key] = (exe, time.perf_counter() - start)
        return _COMPILED[key]
    return _COMPILED[key][0], float("nan")  # compiled for an earlier configuration


def best_time(fn: Callable, args: tuple, repeats: int) -> tuple[float, tuple]:
    """Best of ``repeats`` calls after a warm-up one (of one past 2 s: a first call of a
    large batch pays for fresh memory)."""
    start = time.perf_counter()
    out = jax.block_until_ready(fn(*args))
    best = time.perf_counter() - start
    for _ in range(1 if best > 2.0 else repeats):
        start = time.perf_counter()
        jax.block_until_ready(fn(*args))
        best = min(best, time.perf_counter() - start)
    return best, out


def run_so3jax(name: str, fn: Callable, d: dict, dtype, batch: int, repeats: int) -> dict:
    key = jax.random.key(0)
    args = (key, jnp.asarray(d["X"][:batch], dtype), jnp.asarray(d["uv"][:batch], dtype))
    exe, compile_s = compiled(name, fn, args)
    seconds, (R, t, ok, count) = best_time(exe, args, repeats)
    row = {"time_s": seconds / batch, "compile_s": compile_s}
    row.update(summary(np.asarray(R), np.asarray(t), None if ok is None else ok, d, batch))
    if count is not None:
        row["count_median"] = float(np.median(np.asarray(count)))
    return row


# ---------------------------------------------------------------------------
# The runs
# ---------------------------------------------------------------------------


class Run(NamedTuple):
    """One configuration: which batches and dtypes so3jax runs, whether the peers run,
    and which so3jax contenders (all by default)."""

    scene: str
    points: int
    outliers: float
    batches: tuple[int, ...]
    dtypes: tuple
    peers: bool = True
    only: tuple[str, ...] = ()


def run_config(run: Run, a) -> list[dict]:
    scene, n, outliers, batches, dtypes = run[:5]
    seed = zlib.crc32(f"{scene} {n} {outliers}".encode())
    d = problems(scene, n, outliers, max(batches), seed)
    base = {"scene": scene, "points": n, "outliers": outliers}
    rows = []
    if run.peers and cv2 is not None:
        row = {**base, "contender": ORACLE, "dtype": "float64", "batch": 1}
        row.update(run_oracle(d, min(a.peers, max(batches))))
        rows.append(row)
    if run.peers:
        for name, fn in peer_contenders(outliers):
            row = {**base, "contender": name, "dtype": "float64", "batch": 1}
            row.update(run_peer(fn, d, min(a.peers, max(batches)), a.peer_budget))
            rows.append(row)
            _say(row)
    for name, fn, missing, only_dtypes in so3jax_contenders(outliers, n):
        if run.only and name not in run.only:
            continue
        for dtype in only_dtypes or dtypes:
            for batch in batches:
                row = {**base, "contender": name, "dtype": np.dtype(dtype).name, "batch": batch}
                if fn is None:
                    row["note"] = f"not available ({missing})"
                else:
                    try:
                        row.update(run_so3jax(name, fn, d, dtype, batch, a.repeats))
                    except Exception as err:  # an interface still in flux: say so, go on
                        row["note"] = f"failed: {type(err).__name__}: {str(err)[:120]}"
                rows.append(row)
                _say(row)
    return rows


def census(count: int) -> list[dict]:
    """Wrong successes of so3jax over ``count`` problems of every kind (float64, one
    batch each): the fits without outliers, RANSAC with them; default options and the
    stated noise and tolerance (``STATED``)."""
    rows = []
    for scene in ("general", "planar"):
        for n in (4, 6, 8, 20, 100):
            for outliers in (0.0, 0.3, 0.5, 0.8) if n >= 8 else (0.0,):
                seed = zlib.crc32(f"census {scene} {n} {outliers}".encode())
                d = problems(scene, n, outliers, count, seed)
                if outliers == 0:
                    contenders = [("so3jax fit_camera_pose", _fit), (NOISE, _fit_noise)]
                else:
                    contenders = [("so3jax ransac_camera_pose", _ransac),
                                  (RANSAC_NOISE, _ransac_noise)]  # fmt: skip
                args = (jax.random.key(1), jnp.asarray(d["X"]), jnp.asarray(d["uv"]))
                for name, fn in contenders:
                    exe, _ = compiled(name, fn, args)
                    start = time.perf_counter()
                    R, _, ok, _ = jax.block_until_ready(exe(*args))
                    seconds = time.perf_counter() - start
                    rot = rotation_error_deg(np.asarray(R), d["R"])
                    ok = np.asarray(ok, bool)
                    row = {"scene": scene, "points": n, "outliers": outliers, "contender": name,
                           "problems": count, "success_rate": float(ok.mean()),
                           "wrong_successes": int(np.sum(ok & (rot > WRONG_DEG))),
                           "within_rate": float(np.mean(rot <= WRONG_DEG)),
                           "time_s": seconds / count}  # fmt: skip
                    rows.append(row)
                    print(f"census {scene:7s} n={n:3d} out={outliers:.0%} {name:42s} success "
                          f"{row['success_rate']:.1%}, wrong {row['wrong_successes']}, within "
                          f"{WRONG_DEG:g} deg {row['within_rate']:.1%}", flush=True)  # fmt: skip
    return rows


def census_table(rows: list[dict]) -> str:
    header = ["scene", "points", "outliers", "contender", "problems", "success",
              f"wrong successes (> {WRONG_DEG:g} deg)", f"within {WRONG_DEG:g} deg",
              "time / problem"]  # fmt: skip
    body = [[r["scene"], r["points"], f"{r['outliers']:.0%}", r["contender"], r["problems"],
             f"{r['success_rate']:.1%}", r["wrong_successes"], f"{r['within_rate']:.1%}",
             fmt_time(r["time_s"])] for r in rows]  # fmt: skip
    return markdown_table(header, body)


def _say(row: dict) -> None:
    what = (
        f"{row['scene']:7s} n={row['points']:3d} out={row['outliers']:.0%} "
        f"{row['contender']:32s} {row['dtype']} batch {row['batch']:5d}: "
    )
    if "rot_median_deg" not in row:
        print(what + row.get("note", ""), flush=True)
        return
    print(
        what + f"{fmt_time(row.get('time_s', np.nan))}/problem, rot {row['rot_median_deg']:.3g} / "
        f"{row['rot_p99_deg']:.3g} deg, wrong {_pct(row['wrong_success_rate'])}",
        flush=True,
    )


def _pct(x) -> str:
    return "-" if x is None else f"{100 * x:.0f}%"


def _deg(x: float) -> str:
    return "inf" if not np.isfinite(x) else f"{x:.2g}" if x < 10 else f"{x:.0f}"


def _config(r: dict) -> tuple:
    return r["scene"], r["points"], r["outliers"]


def _kind(name: str) -> str:
    """'ransac' for the robust estimators, 'direct' for the others (oracle: neither)."""
    if name.startswith("oracle"):
        return ""
    return "ransac" if ("Ransac" in name or "PoseLib" in name or "ransac" in name) else "direct"


def add_ratios(rows: list[dict]) -> None:
    """so3jax time / the fastest peer's of the same kind on the same configuration."""
    fastest: dict[tuple, float] = {}
    for p in rows:
        if not p["contender"].startswith(("so3jax", "oracle")):
            key = (*_config(p), _kind(p["contender"]))
            fastest[key] = min(fastest.get(key, np.inf), p["time_s"])
    for r in rows:
        if r["contender"].startswith("so3jax") and "time_s" in r:
            best = fastest.get((*_config(r), _kind(r["contender"])))
            r["ratio_fastest_peer"] = r["time_s"] / best if best else None


def _accuracy(r: dict) -> list[str]:
    if "rot_median_deg" not in r or (r["contender"].startswith("so3jax") and r["batch"] == 1):
        return ["-"] * 5  # one problem: timing only
    return [
        f"{_deg(r['rot_median_deg'])} / {_deg(r['rot_p99_deg'])}", f"{r['t_median']:.2g}",
        _pct(r["success_rate"]), _pct(r["wrong_success_rate"]), str(r["problems"]),
    ]  # fmt: skip


def _note(r: dict) -> str:
    if "count_median" in r:
        what = "hypotheses" if "ransac" in r["contender"] else "steps"
        return f"median {what} {r['count_median']:.0f}"
    return r.get("note", "")


def table(rows: list[dict]) -> str:
    """Every row: contender, dtype, batch, time, ratio, compile, accuracy."""
    header = [
        "scene", "points", "outliers", "contender", "dtype", "batch", "time / problem",
        "so3jax / fastest peer", "compile", "rot. error median / p99 (deg)",
        "t error median", "success", "wrong success", "problems", "note",
    ]  # fmt: skip
    body = []
    for r in rows:
        compile_s = r.get("compile_s", float("nan"))
        so3jax = r["contender"].startswith("so3jax")
        body.append([
            r["scene"], r["points"], f"{r['outliers']:.0%}", r["contender"], r["dtype"],
            r["batch"] if so3jax else "-" if r["contender"] == ORACLE else "loop",
            fmt_time(r.get("time_s", np.nan)), fmt_ratio(r.get("ratio_fastest_peer")),
            f"{compile_s:.2f} s" if np.isfinite(compile_s) else "-", *_accuracy(r), _note(r),
        ])  # fmt: skip
    return markdown_table(header, body)


def _cell(r: dict | None) -> str:
    if r is None or "rot_median_deg" not in r:
        return "-"
    ratio = r.get("ratio_fastest_peer")
    return (
        f"{fmt_time(r.get('time_s', np.nan))}{f' ({fmt_ratio(ratio)}x)' if ratio else ''}; "
        f"{_deg(r['rot_median_deg'])} / {_deg(r['rot_p99_deg'])}; "
        f"{_pct(r['wrong_success_rate'])}"
    )


def _short(name: str) -> str:
    return name.replace("OpenCV solvePnP ", "OpenCV ").replace(" estimate_absolute_pose", "")


def _pick(rows: list[dict], name: str, batch: int) -> dict | None:
    return next((r for r in rows if r["contender"] == name and r["dtype"] == "float64"
                 and r["batch"] == batch), None)  # fmt: skip


def summary_table(rows: list[dict], batch: int) -> str:
    """Per configuration: the oracle, the most accurate peer, so3jax in float64."""
    header = [
        "scene", "points", "outliers", "oracle (deg)", "most accurate peer",
        "its time; median / p99 (deg); wrong success", "fastest peers (direct; RANSAC)",
        "so3jax fit_camera_pose", "so3jax fit_camera_pose noise=1px, 5 deg",
        "so3jax solve_pnp / ransac_camera_pose",
    ]  # fmt: skip
    body = []
    for config in dict.fromkeys(_config(r) for r in rows):
        mine = [r for r in rows if _config(r) == config]
        peers = [r for r in mine if not r["contender"].startswith(("so3jax", "oracle"))]
        if not peers:
            continue
        oracle = next((r for r in mine if r["contender"] == ORACLE), None)
        best = min(peers, key=lambda r: (r["rot_p99_deg"], r["rot_median_deg"], r["time_s"]))
        fastest = []
        for kind in ("direct", "ransac"):
            mine_kind = [r for r in peers if _kind(r["contender"]) == kind]
            if mine_kind:
                fast = min(mine_kind, key=lambda r: r["time_s"])
                fastest.append(f"{_short(fast['contender'])} {fmt_time(fast['time_s'])}")

        closed = "so3jax ransac_camera_pose" if config[2] > 0 else "so3jax solve_pnp"
        body.append([
            config[0], config[1], f"{config[2]:.0%}",
            "-" if oracle is None else f"{_deg(oracle['rot_median_deg'])} / "
            f"{_deg(oracle['rot_p99_deg'])}",
            _short(best["contender"]), _cell(best), "; ".join(fastest),
            _cell(_pick(mine, "so3jax fit_camera_pose", batch)),
            _cell(_pick(mine, NOISE, batch)), _cell(_pick(mine, closed, batch)),
        ])  # fmt: skip
    return markdown_table(header, body)


def main() -> None:
    parser = argparse.ArgumentParser(description=(__doc__ or "PnP").splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="12 points, batch 8, float64: seconds")
    parser.add_argument("--peers", type=int, default=100, help="problems solved by the peers")
    parser.add_argument("--peer-budget", type=float, default=3.0, help="seconds per peer row")
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--json", type=str, default=None, help="write the rows to this file")
    parser.add_argument("--census", type=int, default=10_000,
                        help="problems per kind in the wrong-success census; 0: none")  # fmt: skip
    a = parser.parse_args()
    info = machine_info()
    print(machine_line(info))
    print(f"OpenCV {cv2.__version__ if cv2 else 'absent'}, PoseLib "
          f"{poselib.__version__ if poselib else 'absent'}", flush=True)  # fmt: skip
    dtypes = (np.float32, np.float64)
    if a.quick:  # without ransac_camera_pose, whose compile alone takes ~25 s
        a.peers, a.repeats, a.peer_budget, a.census = 4, 2, 0.5, 0
        runs = [Run("general", 12, f, (8,), (np.float64,), only=QUICK) for f in (0.0, 0.3)]
    else:
        runs = [
            Run(scene, n, f, (100,), dtypes)
            for scene in ("general", "planar")
            for n in (4, 6, 8, 20, 100)
            for f in ((0.0, 0.3, 0.5, 0.8) if n >= 8 else (0.0,))
        ]
        # Batch scaling, so3jax only: batch 1 and 10,000 on two configurations.
        runs += [
            Run("general", 20, 0.0, (1, 10_000), dtypes, peers=False),
            Run("general", 20, 0.3, (1, 10_000), (np.float64,), peers=False, only=RANSAC),
            # RANSAC where the problems need the most rounds: batch 1,000 at 80% outliers.
            Run("general", 20, 0.8, (1000,), (np.float64,), peers=False, only=RANSAC),
            Run("general", 100, 0.8, (1000,), (np.float64,), peers=False, only=RANSAC),
        ]
    rows = [row for run in runs for row in run_config(run, a)]
    add_ratios(rows)
    main_batch = runs[0].batches[0]

    def series(r: dict) -> tuple:
        return *_config(r), r["contender"], r["dtype"]

    scaled = {series(r) for r in rows if r["contender"].startswith("so3jax")
              and r["batch"] != main_batch}  # fmt: skip
    print(f"\nPer configuration (so3jax float64 at batch {main_batch}; each cell: time per "
          "problem (so3jax / fastest peer of its kind); rotation error median / p99 (deg); "
          "wrong-success rate):\n")  # fmt: skip
    print(summary_table(rows, main_batch))
    print(f"\nAll rows at batch {main_batch}:\n")
    print(table([r for r in rows if not r["contender"].startswith("so3jax")
                 or r["batch"] == main_batch]))  # fmt: skip
    if scaled:
        print("\nBatch scaling (so3jax):\n")
        scaling = sorted((r for r in rows if series(r) in scaled),
                         key=lambda r: (*series(r), r["batch"]))  # fmt: skip
        print(table(scaling))
    counted = census(a.census) if a.census else []
    if counted:
        print(f"\nWrong-success census ({a.census} problems per kind, float64, one batch):\n")
        print(census_table(counted))
    if a.json:
        write_json(a.json, {"machine": info, "rows": rows, "census": counted})


if __name__ == "__main__":
    main()
