r"""Accuracy of exp, log, log(exp(w)), distance and the Euler round trip, against mpmath.

For angles theta from 1e-12 to pi, log-spaced towards both ends (theta = 10^-k and
pi - 10^-k), about several fixed axes, the error of so3jax, jaxlie (``jaxlie.SO3``) and
scipy (``Rotation``, float64 only) in float32 and float64:

- exp(w): max entry of exp(w) - exp_ref(w), w the rotation vector rounded to the dtype;
- log(R): |log(R) - w| for R = exp_ref(w) rounded to the dtype, up to the equivalent
  vector w - 2 pi w / |w| (the w / -w ambiguity at pi);
- log(exp(w)): |log(exp(w)) - w|, the same way;
- distance(R1, R2): |distance - theta| for R2 = R1 exp(w), both rounded to the dtype;
- Euler round trip near gimbal lock: extrinsic xyz (roll, pitch, yaw) with pitch =
  pi/2 - delta, max entry of matrix(angles out) - R, the matrix rebuilt in mpmath;
- the derivative of log(exp(w)) along the axis near pi (jvp along n at w = theta n,
  exactly n): |jvp - n|.

References are mpmath at 40 digits, computed from the dtype-rounded inputs. The
"physical limit" curve is what a perfect implementation in the dtype reaches under the
same measure: the mpmath answer for the rounded input (for log and distance: of the
nearest rotation, found by polar iteration), rounded to the dtype.

    python benchmarks/accuracy.py            # 41 + 41 angles, 4 axes: a few minutes
    python benchmarks/accuracy.py --quick    # a few angles: seconds (CI)

Writes a markdown table to stdout, the numbers to ``--json`` and the plots to
``--figures``.
"""

from __future__ import annotations

import argparse
import sys
import warnings
from pathlib import Path

import jax

jax.config.update("jax_enable_x64", True)

import jax.numpy as jnp  # noqa: E402
import mpmath as mp  # noqa: E402
import numpy as np  # noqa: E402
from scipy.spatial.transform import Rotation  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parent))

from _common import machine_info, machine_line, markdown_table, write_json  # noqa: E402

import so3jax as so3  # noqa: E402

Q = so3.quat

try:
    import jaxlie

    SO3 = jaxlie.SO3
except ImportError:  # jaxlie is an optional peer
    jaxlie = None
    SO3 = None

mp.mp.dps = 40
PI = mp.pi

# ---------------------------------------------------------------------------
# mpmath references on 3x3 matrices as nested lists
# ---------------------------------------------------------------------------


def _mpf(x) -> mp.mpf:
    return mp.mpf(float(x))


def mp_exp(w) -> list[list[mp.mpf]]:
    """Rodrigues in mpmath: cos t I + sin t / t [w]x + 2 sin^2(t/2) / t^2 w w^T."""
    x, y, z = (_mpf(c) for c in w)
    t = mp.sqrt(x * x + y * y + z * z)
    if t == 0:
        return [[mp.mpf(int(i == j)) for j in range(3)] for i in range(3)]
    a, b, c = mp.sin(t) / t, 2 * mp.sin(t / 2) ** 2 / (t * t), mp.cos(t)
    v = (x, y, z)
    K = [[0, -z, y], [z, 0, -x], [-y, x, 0]]
    return [
        [(c if i == j else 0) + a * K[i][j] + b * v[i] * v[j] for j in range(3)] for i in range(3)
    ]


def _mul(A, B):
    return [[sum(A[i][k] * B[k][j] for k in range(3)) for j in range(3)] for i in range(3)]


def _t(A):
    return [[A[j][i] for j in range(3)] for i in range(3)]


def _inv_t(A):
    """(A^-1)^T = cofactor matrix / det."""
    C = [
        [
            A[(i + 1) % 3][(j + 1) % 3] * A[(i + 2) % 3][(j + 2) % 3]
            - A[(i + 1) % 3][(j + 2) % 3] * A[(i + 2) % 3][(j + 1) % 3]
            for j in range(3)
        ]
        for i in range(3)
    ]
    det = sum(A[0][j] * C[0][j] for j in range(3))
    return [[C[i][j] / det for j in range(3)] for i in range(3)]


def mp_project(M) -> list[list[mp.mpf]]:
    """Nearest rotation of a near-rotation M by the polar iteration X <- (X + X^-T) / 2."""
    X = [[_mpf(M[i][j]) for j in range(3)] for i in range(3)]
    for _ in range(6):
        Y = _inv_t(X)
        X = [[(X[i][j] + Y[i][j]) / 2 for j in range(3)] for i in range(3)]
    return X


def mp_log(R) -> list[mp.mpf]:
    """Rotation vector (norm in [0, pi]) of an exact rotation, by Shepperd's method."""
    tr = R[0][0] + R[1][1] + R[2][2]
    t = [1 + tr, 1 + 2 * R[0][0] - tr, 1 + 2 * R[1][1] - tr, 1 + 2 * R[2][2] - tr]
    k = max(range(4), key=lambda i: t[i])
    col = [
        [t[0], R[2][1] - R[1][2], R[0][2] - R[2][0], R[1][0] - R[0][1]],
        [R[2][1] - R[1][2], t[1], R[0][1] + R[1][0], R[0][2] + R[2][0]],
        [R[0][2] - R[2][0], R[0][1] + R[1][0], t[2], R[1][2] + R[2][1]],
        [R[1][0] - R[0][1], R[0][2] + R[2][0], R[1][2] + R[2][1], t[3]],
    ][k]
    n = mp.sqrt(sum(c * c for c in col))
    q = [c / n for c in col]
    if q[0] < 0:
        q = [-c for c in q]
    s = mp.sqrt(q[1] ** 2 + q[2] ** 2 + q[3] ** 2)
    if s == 0:
        return [mp.mpf(0)] * 3
    theta = 2 * mp.atan2(s, q[0])
    return [theta * c / s for c in q[1:]]


def wrapped(w) -> list[mp.mpf]:
    """The principal rotation vector of w (norm in [0, pi]) in mpmath."""
    v = [_mpf(c) for c in w]
    t = mp.sqrt(sum(c * c for c in v))
    if t <= PI:
        return v
    return [c * (1 - 2 * PI / t) for c in v]


def mp_euler_xyz(a) -> list[list[mp.mpf]]:
    """Extrinsic xyz: Rz(a2) Ry(a1) Rx(a0)."""
    a0, a1, a2 = (_mpf(c) for c in a)
    c0, s0, c1, s1, c2, s2 = mp.cos(a0), mp.sin(a0), mp.cos(a1), mp.sin(a1), mp.cos(a2), mp.sin(a2)
    Rx = [[1, 0, 0], [0, c0, -s0], [0, s0, c0]]
    Ry = [[c1, 0, s1], [0, 1, 0], [-s1, 0, c1]]
    Rz = [[c2, -s2, 0], [s2, c2, 0], [0, 0, 1]]
    return _mul(Rz, _mul(Ry, Rx))


def to_np(A) -> np.ndarray:
    return (
        np.array([[float(x) for x in row] for row in A])
        if isinstance(A[0], list)
        else (np.array([float(x) for x in A]))
    )


# ---------------------------------------------------------------------------
# The contenders
# ---------------------------------------------------------------------------


def _jl_distance(A, B):
    w = (SO3.from_matrix(A).inverse() @ SO3.from_matrix(B)).log()
    return jnp.sqrt(jnp.sum(w * w, axis=-1))


def _np(x) -> np.ndarray:
    return np.asarray(x, dtype=np.float64)


def libraries(dtype) -> dict[str, dict]:
    """Per library: exp, log, roundtrip, distance, euler (xyz), and the round trip to jvp."""
    libs = {
        "so3jax": {
            "exp": jax.jit(so3.exp),
            "log": jax.jit(so3.log),
            "roundtrip": jax.jit(lambda w: so3.log(so3.exp(w))),
            "distance": jax.jit(so3.distance),
            "euler": jax.jit(lambda R: so3.euler.from_matrix(R, "xyz")),
            "jvp_fn": lambda w: so3.log(so3.exp(w)),
        },
        "so3jax quat": {
            "roundtrip": jax.jit(lambda w: Q.to_rotvec(Q.from_rotvec(w))),
            "jvp_fn": lambda w: Q.to_rotvec(Q.from_rotvec(w)),
        },
    }
    if SO3 is not None:
        libs["jaxlie"] = {
            "exp": jax.jit(lambda w: SO3.exp(w).as_matrix()),
            "log": jax.jit(lambda R: SO3.from_matrix(R).log()),
            "roundtrip": jax.jit(lambda w: SO3.exp(w).log()),
            "distance": jax.jit(_jl_distance),
            "euler": jax.jit(lambda R: jnp.stack(SO3.from_matrix(R).as_rpy_radians(), axis=-1)),
            "jvp_fn": lambda w: SO3.exp(w).log(),
        }
    if np.dtype(dtype) == np.float64:
        libs["scipy"] = {
            "exp": lambda w: Rotation.from_rotvec(w).as_matrix(),
            "log": lambda R: Rotation.from_matrix(R).as_rotvec(),
            "roundtrip": lambda w: Rotation.from_rotvec(w).as_rotvec(),
            "distance": lambda A, B: (
                Rotation.from_matrix(A).inv() * Rotation.from_matrix(B)
            ).magnitude(),
            "euler": lambda R: Rotation.from_matrix(R).as_euler("xyz"),
        }
    return libs


# ---------------------------------------------------------------------------
# Measurements
# ---------------------------------------------------------------------------


def angle_grid(k: int) -> tuple[np.ndarray, np.ndarray]:
    """(theta, pi - theta in float64): 10^-12 .. 1, then pi - 1 .. pi - 10^-12, and pi."""
    small = np.logspace(-12, 0, k)
    gap = np.logspace(0, -12, k)[1:]
    near_pi = [float(PI - mp.mpf(g)) for g in gap]
    theta = np.concatenate([small, near_pi, [np.pi]])
    gap_all = np.concatenate([[float(PI - mp.mpf(t)) for t in small], gap, [0.0]])
    return theta, gap_all


def test_axes(m: int) -> np.ndarray:
    rng = np.random.default_rng(20261213)
    v = np.concatenate([[[1.0, 0.0, 0.0], [1.0, 1.0, 1.0]], rng.normal(size=(max(m - 2, 0), 3))])
    return (v / np.linalg.norm(v, axis=-1, keepdims=True))[:m]


def hi_lo(x) -> tuple[np.ndarray, np.ndarray]:
    """An mpmath array as float64 head + tail, so out - ref is exact to ~1e-32."""
    flat = np.asarray(x, dtype=object).ravel()
    hi = np.array([float(c) for c in flat])
    lo = np.array([float(c - mp.mpf(h)) for c, h in zip(flat, hi, strict=True)])
    shape = np.asarray(x, dtype=object).shape
    return hi.reshape(shape), lo.reshape(shape)


def diff(out: np.ndarray, ref) -> np.ndarray:
    """out - ref for float64 out and an mpmath ref, without rounding ref first."""
    hi, lo = hi_lo(ref)
    return (np.asarray(out, np.float64) - hi) - lo


def _vec_err(out: np.ndarray, ref_mp: list) -> float:
    """|out - ref| up to the equivalent vector ref - 2 pi ref / |ref| (used near pi)."""
    t = mp.sqrt(sum(c * c for c in ref_mp))
    e = np.linalg.norm(diff(out, ref_mp))
    if t > 0:
        e = min(e, np.linalg.norm(diff(out, [c * (1 - 2 * PI / t) for c in ref_mp])))
    return float(e)


def measure_angles(dtype, theta: np.ndarray, axes: np.ndarray) -> dict:
    """Errors per library and function, shape (len(theta),): max over the axes."""
    dtype = np.dtype(dtype)
    T, A = len(theta), len(axes)
    w = (theta[:, None, None] * axes[None]).reshape(-1, 3).astype(dtype)
    R1_64 = Rotation.random(A, random_state=4).as_matrix()
    R1_mp = [[[_mpf(x) for x in row] for row in R] for R in R1_64]
    exp_ref, R_d, R2_d, R1_d, w_ref = [], [], [], [], []
    limit = {"exp": [], "log": [], "distance": []}
    for i, wi in enumerate(w):
        E = mp_exp(wi)
        exp_ref.append(E)
        Ed = to_np(E).astype(dtype)
        R_d.append(Ed)
        ref = wrapped(wi)
        w_ref.append(ref)
        limit["exp"].append(np.abs(diff(Ed, E)).max())
        best = np.array([float(c) for c in mp_log(mp_project(Ed))]).astype(dtype)
        limit["log"].append(_vec_err(best.astype(np.float64), ref))
        R1 = R1_mp[i % A]
        R2 = _mul(R1, E)
        R1_d.append(to_np(R1).astype(dtype))
        R2_d.append(to_np(R2).astype(dtype))
        rel = _mul(_t(mp_project(R1_d[-1])), mp_project(R2_d[-1]))
        best_angle = dtype.type(float(mp.sqrt(sum(c * c for c in mp_log(rel)))))
        angle_ref = mp.sqrt(sum(c * c for c in ref))
        limit["distance"].append(abs(float(diff(best_angle, angle_ref))))
    R_d, R1_d, R2_d = np.stack(R_d), np.stack(R1_d), np.stack(R2_d)
    angle_ref = [mp.sqrt(sum(c * c for c in r)) for r in w_ref]

    def per_theta(e: list | np.ndarray) -> list[float]:
        e = np.asarray(e, np.float64).reshape(T, A)
        return [float(x) for x in np.where(np.isnan(e).any(-1), np.nan, e.max(-1))]

    out = {"limit": {k: per_theta(v) for k, v in limit.items()}}
    out["limit"]["roundtrip"] = out["limit"]["log"]
    for name, lib in libraries(dtype).items():
        res = {}
        cast = (lambda x: x) if name == "scipy" else jnp.asarray
        if "exp" in lib:
            got = _np(lib["exp"](cast(w)))
            res["exp"] = per_theta(
                [np.abs(diff(g, E)).max() for g, E in zip(got, exp_ref, strict=True)]
            )
        if "log" in lib:
            got = _np(lib["log"](cast(R_d)))
            res["log"] = per_theta([_vec_err(g, r) for g, r in zip(got, w_ref, strict=True)])
        if "roundtrip" in lib:
            got = _np(lib["roundtrip"](cast(w)))
            res["roundtrip"] = per_theta([_vec_err(g, r) for g, r in zip(got, w_ref, strict=True)])
        if "distance" in lib:
            got = _np(lib["distance"](cast(R1_d), cast(R2_d)))
            res["distance"] = per_theta(np.abs(diff(got, angle_ref)))
        out[name] = res
    return out


def measure_derivative(dtype, gap: np.ndarray, axes: np.ndarray) -> dict:
    """|d/ds log(exp((theta + s) n)) - n| at theta = pi - gap (the exact derivative is n)."""
    dtype = np.dtype(dtype)
    theta = np.array([float(PI - mp.mpf(g)) for g in gap])
    n = np.broadcast_to(axes[None], (len(theta), len(axes), 3)).reshape(-1, 3)
    w = (np.repeat(theta, len(axes))[:, None] * n).astype(dtype)
    n_d = n.astype(dtype)
    out = {}
    for name, lib in libraries(dtype).items():
        if "jvp_fn" not in lib:
            continue
        f = lib["jvp_fn"]
        jvp = jax.jit(lambda w, n, f=f: jax.jvp(f, (w,), (n,))[1])
        got = _np(jvp(jnp.asarray(w), jnp.asarray(n_d)))
        e = np.linalg.norm(got - n, axis=-1).reshape(len(theta), len(axes))
        out[name] = [float(x) for x in np.where(np.isnan(e).any(-1), np.nan, e.max(-1))]
    return out


def measure_euler(dtype, delta: np.ndarray, m: int) -> dict:
    """Round trip matrix -> Euler xyz -> matrix at pitch = +-(pi/2 - delta)."""
    dtype = np.dtype(dtype)
    rng = np.random.default_rng(5)
    outer = rng.uniform(-np.pi, np.pi, size=(m, 2))
    angles, R_exact = [], []
    for d in delta:
        for sign in (1, -1):
            for a0, a2 in outer:
                a = (a0, float(sign * (PI / 2 - mp.mpf(d))), a2)
                angles.append(a)
                R_exact.append(mp_euler_xyz(a))
    R_d = np.stack([to_np(R).astype(dtype) for R in R_exact])
    k = 2 * m
    limit = [np.abs(diff(R_d[i], R)).max() for i, R in enumerate(R_exact)]
    out = {"limit": [float(x) for x in np.asarray(limit).reshape(-1, k).max(-1)]}
    for name, lib in libraries(dtype).items():
        if "euler" not in lib:
            continue
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # scipy warns at gimbal lock
            got = _np(lib["euler"](R_d if name == "scipy" else jnp.asarray(R_d)))
        errs = []
        for g, R in zip(got, R_exact, strict=True):
            if not np.all(np.isfinite(g)):
                errs.append(np.nan)
                continue
            rebuilt = mp_euler_xyz(g)
            errs.append(
                max(abs(float(rebuilt[i][j] - R[i][j])) for i in range(3) for j in range(3))
            )
        e = np.asarray(errs).reshape(-1, k)
        out[name] = [float(x) for x in np.where(np.isnan(e).any(-1), np.nan, e.max(-1))]
        out[f"{name}_nan_fraction"] = float(np.isnan(np.asarray(errs)).mean())
    return out


# ---------------------------------------------------------------------------
# Report and plots
# ---------------------------------------------------------------------------

FUNCS = [
    ("exp", "exp(w)"),
    ("log", "log(R)"),
    ("roundtrip", "log(exp(w))"),
    ("distance", "distance"),
]
STYLE = {
    "so3jax": ("tab:blue", "o"),
    "so3jax quat": ("tab:cyan", "s"),
    "jaxlie": ("tab:orange", "^"),
    "scipy": ("tab:green", "v"),
    "limit": ("0.5", ""),
}


def _max(xs, mask=None) -> float:
    x = np.asarray(xs, np.float64)
    if mask is not None:
        x = x[mask]
    return float(np.nan) if np.isnan(x).any() else float(x.max())


def summary(results: dict, gap: np.ndarray) -> str:
    near = gap <= 1e-5
    rows = []
    for key, label in FUNCS:
        for dtype in ("float32", "float64"):
            r = results["angles"][dtype]
            for lib in ("so3jax", "so3jax quat", "jaxlie", "scipy", "limit"):
                errs = r["limit"].get(key) if lib == "limit" else r.get(lib, {}).get(key)
                if errs is None:
                    continue
                rows.append([label, dtype, lib, f"{_max(errs):.2e}", f"{_max(errs, near):.2e}"])
    dnear = np.asarray(results["derivative_gap"]) <= 1e-5
    for dtype in ("float32", "float64"):
        for lib, errs in results["derivative"][dtype].items():
            label = "d/ds log(exp(s n)), s near pi"
            rows.append([label, dtype, lib, f"{_max(errs):.2e}", f"{_max(errs, dnear):.2e}"])
    lock = np.asarray(results["euler_delta"]) <= 1e-5
    for dtype in ("float32", "float64"):
        e = results["euler"][dtype]
        for lib in ("so3jax", "jaxlie", "scipy", "limit"):
            if lib in e:
                nan = e.get(f"{lib}_nan_fraction", 0.0)
                cells = [f"{np.nanmax(e[lib]):.2e}", f"{np.nanmax(np.asarray(e[lib])[lock]):.2e}"]
                if nan:
                    cells[0] += f" ({nan:.0%} NaN)"
                label = "Euler xyz round trip, pitch = +-(pi/2 - delta)"
                rows.append([label, dtype, lib, *cells])
    header = [
        "quantity",
        "dtype",
        "library",
        "max error, all angles",
        "max, pi - 1e-5 .. pi (Euler: delta <= 1e-5)",
    ]
    return markdown_table(header, rows)


def plot(results: dict, theta: np.ndarray, gap: np.ndarray, figures: Path) -> list[Path]:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    figures.mkdir(parents=True, exist_ok=True)
    floor = 1e-19
    small = theta <= 1.0
    big = ~small

    def line(ax, x, y, lib, dtype, label=True):
        color, marker = STYLE[lib]
        y = np.maximum(np.asarray(y, np.float64), floor)
        ls = "-" if dtype == "float64" else "--"
        lab = f"{lib} {dtype}" if label else None
        if lib == "limit":
            ax.plot(
                x, y, color=color, ls=ls, lw=1, label=f"physical limit {dtype}" if label else None
            )
        else:
            ax.plot(x, y, color=color, ls=ls, marker=marker, ms=3, lw=1, label=lab)

    fig, axs = plt.subplots(2, 4, figsize=(17, 7.5), sharey=True)
    for col, (key, label) in enumerate(FUNCS):
        for row, (mask, xs, xlabel) in enumerate(
            [(small, theta, "theta (rad)"), (big, gap, "pi - theta (rad)")]
        ):
            ax = axs[row, col]
            for dtype in ("float32", "float64"):
                r = results["angles"][dtype]
                for lib in ("limit", "so3jax", "jaxlie", "scipy"):
                    errs = r["limit"].get(key) if lib == "limit" else r.get(lib, {}).get(key)
                    if errs is None:
                        continue
                    x = np.maximum(xs[mask], 1e-13)
                    line(ax, x, np.asarray(errs)[mask], lib, dtype, label=(row, col) == (0, 0))
            ax.set_xscale("log")
            ax.set_yscale("log")
            ax.set_xlabel(xlabel)
            ax.set_ylim(floor, 1e-3)
            ax.grid(True, which="major", alpha=0.3)
            if row == 0:
                ax.set_title(f"{label} error")
        axs[1, col].invert_xaxis()
    axs[0, 0].set_ylabel("error (rad or matrix entry)")
    axs[1, 0].set_ylabel("error (rad or matrix entry)")
    fig.legend(loc="lower center", ncol=4, fontsize=8)
    fig.suptitle("so3jax vs jaxlie vs scipy against mpmath (dashed float32, solid float64)")
    fig.tight_layout(rect=(0, 0.08, 1, 0.96))
    p1 = figures / "accuracy.png"
    fig.savefig(p1, dpi=110)
    plt.close(fig)

    fig, axs = plt.subplots(1, 2, figsize=(12, 4.2))
    dgap = results["derivative_gap"]
    for dtype in ("float32", "float64"):
        for lib, errs in results["derivative"][dtype].items():
            line(axs[0], np.maximum(dgap, 1e-13), errs, lib, dtype)
        e = results["euler"][dtype]
        for lib in ("limit", "so3jax", "jaxlie", "scipy"):
            if lib in e:
                y = np.asarray(e[lib], np.float64)
                line(axs[1], results["euler_delta"], np.where(np.isnan(y), 1e-3, y), lib, dtype)
    axs[0].set_title("derivative of log(exp(w)) along the axis")
    axs[0].set_xlabel("pi - theta (rad)")
    axs[0].set_ylabel("|jvp - n|")
    axs[1].set_title("Euler xyz round trip near gimbal lock (NaN drawn at 1e-3)")
    axs[1].set_xlabel("pi/2 - |pitch| (rad)")
    axs[1].set_ylabel("max entry error")
    for ax in axs:
        ax.set_xscale("log")
        ax.set_yscale("log")
        ax.invert_xaxis()
        ax.grid(True, alpha=0.3)
        ax.legend(fontsize=7)
    fig.tight_layout()
    p2 = figures / "accuracy_derivative_euler.png"
    fig.savefig(p2, dpi=110)
    plt.close(fig)
    return [p1, p2]


def main(argv: list[str] | None = None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="a few angles, 2 axes: seconds")
    parser.add_argument("--angles", type=int, default=41, help="angles per end of [0, pi]")
    parser.add_argument("--axes", type=int, default=4)
    here = Path(__file__).resolve().parent
    parser.add_argument("--json", default=str(here / "results" / "accuracy.json"))
    parser.add_argument("--figures", default=str(here / "figures"))
    parser.add_argument("--no-plot", action="store_true")
    args = parser.parse_args(argv)
    if args.quick:
        args.angles, args.axes = 5, 2
    theta, gap = angle_grid(args.angles)
    axes = test_axes(args.axes)
    dgap = np.concatenate([np.logspace(0, -12, args.angles), [0.0]])[:-1]
    delta = np.concatenate([np.logspace(0, -12, args.angles), [0.0]])
    results = {
        "machine": machine_info(),
        "theta": theta,
        "gap": gap,
        "derivative_gap": dgap,
        "euler_delta": delta,
        "angles": {},
        "derivative": {},
        "euler": {},
    }
    for dtype in ("float32", "float64"):
        print(f"measuring {dtype} ...", file=sys.stderr, flush=True)
        results["angles"][dtype] = measure_angles(dtype, theta, axes)
        results["derivative"][dtype] = measure_derivative(dtype, dgap, axes)
        results["euler"][dtype] = measure_euler(dtype, delta, args.axes)
    print(f"Machine: {machine_line(results['machine'])}.\n")
    print(
        f"{len(theta)} angles x {len(axes)} axes; mpmath {mp.__version__} at {mp.mp.dps} digits.\n"
    )
    print(summary(results, gap))
    write_json(args.json, results)
    if not args.no_plot:
        for p in plot(results, theta, gap, Path(args.figures)):
            print(f"\nplot: {p}")
    print(f"raw numbers: {args.json}")
    return results


if __name__ == "__main__":
    main()
