"""User-level rotation jobs side by side: so3jax, jaxlie's SO3 and scipy's Rotation.

Each job (rotation vector -> matrix, matrix -> rotation vector, compose, apply to
points, matrix <-> quaternion, right Jacobian and its inverse, distance, Euler angles)
is done by so3jax, by jaxlie (``jaxlie.SO3``, a wxyz quaternion inside) and by scipy
(``Rotation``, float64 only, array in -> array out, construction included) on the same
inputs, in one process, timed round-robin (see ``_common.py``). Where jaxlie's natural
representation is a quaternion the job is timed twice: on quaternions (jaxlie's natural
path, against so3jax.quat) and on matrices (jaxlie goes through ``SO3.from_matrix`` /
``as_matrix``, against so3jax's matrix functions). Every pairing is checked to give the
same answer before it is timed.

Also measured: jit compile time per op; a chain of 50 steps unrolled in one jit and a
``lax.scan`` of 1000 steps, per step against one jitted call (the XLA fusion trap); the
gradient of a batched sum(log(compose(R, exp(w)))); and the copy bound of each job, a
kernel that reads the same input bytes and writes the same output bytes with one add
per element.

    python benchmarks/bench_ops.py                       # batch 1, 1e3, 1e6; f32 and f64
    python benchmarks/bench_ops.py --quick               # seconds (CI)
    python benchmarks/bench_ops.py --sizes 1000000 --dtypes float32 --repeats 9

Writes a markdown report to stdout and the raw numbers to ``--json``.
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import jax

jax.config.update("jax_enable_x64", True)

import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402
from scipy.spatial.transform import Rotation  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parent))

from _common import (  # noqa: E402
    Contender,
    copy_bound_fn,
    fmt_ratio,
    fmt_time,
    machine_info,
    machine_line,
    markdown_table,
    race,
    write_json,
)

import so3jax as so3  # noqa: E402

Q = so3.quat

try:
    import jaxlie

    SO3 = jaxlie.SO3
except ImportError:  # jaxlie is an optional peer
    jaxlie = None
    SO3 = None


# ---------------------------------------------------------------------------
# The jobs
# ---------------------------------------------------------------------------


@dataclass
class Job:
    name: str
    args: tuple[str, ...]  # names of the inputs (see make_inputs)
    so3jax: Callable
    jaxlie: Callable | None
    scipy: Callable | None
    jaxlie_note: str = ""


def _sp_mat(R):
    return Rotation.from_matrix(R, assume_valid=True)


def _sp_quat(q):
    return Rotation.from_quat(q, scalar_first=True)


def _jl_norm(w):
    return jnp.sqrt(jnp.sum(w * w, axis=-1))


def _jl_right_jacobian(w):
    # jaxlie has no public SO(3) Jacobian of exp; its private left Jacobian at -w is J_r(w).
    return jaxlie._so3._SO3_jac_left(-w, SO3.exp(-w).as_matrix())


def _jl_right_jacobian_inverse(w):
    return jaxlie._so3._SO3_jac_left_inv(-w)


JOBS = [
    Job(
        "exp: rotvec -> matrix",
        ("w",),
        so3.exp,
        lambda w: SO3.exp(w).as_matrix(),
        lambda w: Rotation.from_rotvec(w).as_matrix(),
    ),
    Job(
        "exp: rotvec -> quaternion",
        ("w",),
        Q.from_rotvec,
        lambda w: SO3.exp(w).wxyz,
        lambda w: Rotation.from_rotvec(w).as_quat(scalar_first=True),
    ),
    Job(
        "log: matrix -> rotvec",
        ("R1",),
        so3.log,
        lambda R: SO3.from_matrix(R).log(),
        lambda R: _sp_mat(R).as_rotvec(),
    ),
    Job(
        "log: quaternion -> rotvec",
        ("q1",),
        Q.to_rotvec,
        lambda q: SO3(q).log(),
        lambda q: _sp_quat(q).as_rotvec(),
    ),
    Job(
        "compose: matrices",
        ("R1", "R2"),
        so3.compose,
        lambda A, B: (SO3.from_matrix(A) @ SO3.from_matrix(B)).as_matrix(),
        lambda A, B: (_sp_mat(A) * _sp_mat(B)).as_matrix(),
    ),
    Job(
        "compose: quaternions (multiply)",
        ("q1", "q2"),
        Q.multiply,
        lambda p, q: (SO3(p) @ SO3(q)).wxyz,
        lambda p, q: (_sp_quat(p) * _sp_quat(q)).as_quat(scalar_first=True),
    ),
    Job(
        "apply: matrix, points",
        ("R1", "v"),
        so3.apply,
        lambda R, v: SO3.from_matrix(R) @ v,
        lambda R, v: _sp_mat(R).apply(v),
    ),
    Job(
        "apply: quaternion, points",
        ("q1", "v"),
        Q.apply,
        lambda q, v: SO3(q) @ v,
        lambda q, v: _sp_quat(q).apply(v),
    ),
    Job(
        "quaternion -> matrix",
        ("q1",),
        Q.to_matrix,
        lambda q: SO3(q).as_matrix(),
        lambda q: _sp_quat(q).as_matrix(),
    ),
    Job(
        "matrix -> quaternion",
        ("R1",),
        Q.from_matrix,
        lambda R: SO3.from_matrix(R).wxyz,
        lambda R: _sp_mat(R).as_quat(scalar_first=True),
    ),
    Job(
        "right Jacobian J_r(w)",
        ("w",),
        so3.right_jacobian,
        _jl_right_jacobian,
        None,
        "private _SO3_jac_left(-w)",
    ),
    Job(
        "right Jacobian inverse J_r^-1(w)",
        ("w",),
        so3.right_jacobian_inverse,
        _jl_right_jacobian_inverse,
        None,
        "private _SO3_jac_left_inv(-w)",
    ),
    Job(
        "jlog: J_r^-1(log q)",
        ("q1",),
        lambda q: so3.right_jacobian_inverse(Q.to_rotvec(q)),
        lambda q: SO3(q).jlog(),
        None,
        "SO3.jlog",
    ),
    Job(
        "distance: matrices",
        ("R1", "R2"),
        so3.distance,
        lambda A, B: _jl_norm((SO3.from_matrix(A).inverse() @ SO3.from_matrix(B)).log()),
        lambda A, B: (_sp_mat(A).inv() * _sp_mat(B)).magnitude(),
    ),
    Job(
        "distance: quaternions",
        ("q1", "q2"),
        Q.distance,
        lambda p, q: _jl_norm((SO3(p).inverse() @ SO3(q)).log()),
        lambda p, q: (_sp_quat(p).inv() * _sp_quat(q)).magnitude(),
    ),
    Job(
        "Euler xyz -> matrix",
        ("rpy",),
        lambda a: so3.euler.to_matrix(a, "xyz"),
        lambda a: SO3.from_rpy_radians(a[..., 0], a[..., 1], a[..., 2]).as_matrix(),
        lambda a: Rotation.from_euler("xyz", a).as_matrix(),
        "from_rpy_radians",
    ),
    Job(
        "matrix -> Euler xyz",
        ("R1",),
        lambda R: so3.euler.from_matrix(R, "xyz"),
        lambda R: jnp.stack(SO3.from_matrix(R).as_rpy_radians(), axis=-1),
        lambda R: _sp_mat(R).as_euler("xyz"),
        "as_rpy_radians",
    ),
]


def make_inputs(n: int, seed: int = 0) -> dict[str, np.ndarray]:
    """float64 inputs from scipy (an independent generator): rotations, points, angles."""
    r1 = Rotation.random(n, random_state=seed)
    r2 = Rotation.random(n, random_state=seed + 1)
    return {
        "w": r1.as_rotvec(),
        "R1": r1.as_matrix(),
        "R2": r2.as_matrix(),
        "q1": r1.as_quat(scalar_first=True),
        "q2": r2.as_quat(scalar_first=True),
        "v": np.random.default_rng(seed).normal(size=(n, 3)),
        "rpy": r1.as_euler("xyz"),
    }


def _same(a, b) -> float:
    """Max difference, sign-blind for quaternions (q and -q are one rotation)."""
    a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
    if a.shape[-1:] == (4,):
        return float(np.minimum(np.abs(a - b).max(-1), np.abs(a + b).max(-1)).max())
    return float(np.abs(a - b).max())


def check_pairings(jobs: list[Job], use_jaxlie: bool, use_scipy: bool) -> None:
    """Every contender of a job must compute the same thing (float64, 64 rotations)."""
    data = make_inputs(64, seed=7)
    for job in jobs:
        args = [data[a] for a in job.args]
        ref = np.asarray(job.so3jax(*(jnp.asarray(x) for x in args)))
        others = []
        if use_jaxlie and job.jaxlie is not None:
            others.append(("jaxlie", job.jaxlie(*(jnp.asarray(x) for x in args))))
        if use_scipy and job.scipy is not None:
            others.append(("scipy", job.scipy(*args)))
        for name, out in others:
            err = _same(ref, out)
            if not err < 1e-8:
                raise AssertionError(f"{job.name}: {name} differs from so3jax by {err:.2e}")


# ---------------------------------------------------------------------------
# Ops at each batch size and dtype
# ---------------------------------------------------------------------------


def run_ops(jobs, sizes, dtypes, repeats, use_jaxlie, use_scipy) -> list[dict]:
    rows = []
    for n in sizes:
        data64 = make_inputs(n)
        for dtype in dtypes:
            data = {k: jnp.asarray(x.astype(dtype)) for k, x in data64.items()}
            for job in jobs:
                args = tuple(data[a] for a in job.args)
                out = jax.eval_shape(job.so3jax, *args)
                contenders = [Contender("so3jax", job.so3jax, args)]
                if use_jaxlie and job.jaxlie is not None:
                    contenders.append(Contender("jaxlie", job.jaxlie, args))
                if use_scipy and job.scipy is not None:
                    sp_args = tuple(data64[a] for a in job.args)
                    contenders.append(Contender("scipy", job.scipy, sp_args, jit=False))
                contenders.append(Contender("copy", copy_bound_fn(out.shape), args))
                res = race(contenders, repeats)
                row = {
                    "job": job.name,
                    "n": n,
                    "dtype": np.dtype(dtype).name,
                    "jaxlie_note": job.jaxlie_note,
                    "bytes": int(sum(a.nbytes for a in args) + out.size * out.dtype.itemsize),
                }
                for name, t in res.items():
                    row[f"{name}_s"] = t.median_s
                    row[f"{name}_compile_s"] = t.compile_s
                    row[f"{name}_samples_s"] = t.samples
                if "jaxlie" in res:
                    jl_out = jax.eval_shape(job.jaxlie, *args)
                    row["jaxlie_out_dtype"] = np.dtype(jl_out.dtype).name
                rows.append(row)
                print(
                    f"  {job.name:34s} n={n:<8d} {row['dtype']:8s} "
                    + " ".join(f"{k}={fmt_time(t.median_s)}" for k, t in res.items()),
                    file=sys.stderr,
                    flush=True,
                )
    return rows


# ---------------------------------------------------------------------------
# Chains, scan, gradient
# ---------------------------------------------------------------------------


def _unrolled(step: Callable, steps: int) -> Callable:
    def f(x, *args):
        for _ in range(steps):
            x = step(x, *args)
        return x

    return f


def _scanned(step: Callable, steps: int) -> Callable:
    def f(x, *args):
        def body(carry, _):
            return step(carry, *args), None

        return jax.lax.scan(body, x, None, length=steps)[0]

    return f


def chain_steps(use_jaxlie: bool) -> dict[str, list[tuple[str, Callable, tuple[str, ...]]]]:
    """Step functions x -> step(x, *args); the carry is the first named input."""
    steps = {
        "compose": [
            ("so3jax compose (matrix)", lambda R, B: so3.compose(R, B), ("R1", "R2")),
            ("so3jax quat.multiply", lambda p, q: Q.multiply(p, q), ("q1", "q2")),
        ],
        "apply": [
            ("so3jax apply (matrix)", lambda v, R: so3.apply(R, v), ("v", "R1")),
            ("so3jax quat.apply", lambda v, q: Q.apply(q, v), ("v", "q1")),
        ],
        "log(compose(R, exp(w)))": [
            (
                "so3jax (matrix)",
                lambda w, R: so3.log(so3.compose(R, so3.exp(w))),
                ("w", "R1"),
            ),
            (
                "so3jax (quaternion)",
                lambda w, q: Q.to_rotvec(Q.multiply(q, Q.from_rotvec(w))),
                ("w", "q1"),
            ),
        ],
    }
    if use_jaxlie:
        # jaxlie's apply returns float64 for float32 input under x64; cast to keep the carry.
        steps["compose"].append(
            ("jaxlie SO3 @ SO3", lambda p, q: (SO3(p) @ SO3(q)).wxyz, ("q1", "q2"))
        )
        steps["apply"].append(
            ("jaxlie SO3 @ v", lambda v, q: (SO3(q) @ v).astype(v.dtype), ("v", "q1"))
        )
        steps["log(compose(R, exp(w)))"].append(
            ("jaxlie", lambda w, q: (SO3(q) @ SO3.exp(w)).log().astype(w.dtype), ("w", "q1"))
        )
    return steps


def run_chains(
    batch, chain_len, scan_len, repeats, use_jaxlie, ops=None, dtype=np.float32
) -> list[dict]:
    data = {k: jnp.asarray(x.astype(dtype)) for k, x in make_inputs(batch, seed=3).items()}
    rows = []
    for op, contenders in chain_steps(use_jaxlie).items():
        if ops is not None and op not in ops:
            continue
        race_in = []
        for name, step, names in contenders:
            args = tuple(data[a] for a in names)
            race_in += [
                Contender(f"{name}|single", step, args),
                Contender(f"{name}|chain", _unrolled(step, chain_len), args),
                Contender(f"{name}|scan", _scanned(step, scan_len), args),
            ]
        res = race(race_in, repeats)
        for name, _, _ in contenders:
            single, chain, scan = (res[f"{name}|{k}"] for k in ("single", "chain", "scan"))
            rows.append(
                {
                    "op": op,
                    "contender": name,
                    "batch": batch,
                    "dtype": np.dtype(dtype).name,
                    "single_s": single.median_s,
                    "chain_len": chain_len,
                    "chain_s": chain.median_s,
                    "chain_per_step_s": chain.median_s / chain_len,
                    "chain_compile_s": chain.compile_s,
                    "scan_len": scan_len,
                    "scan_s": scan.median_s,
                    "scan_per_step_s": scan.median_s / scan_len,
                    "scan_compile_s": scan.compile_s,
                }
            )
            r = rows[-1]
            print(
                f"  {op:26s} {name:26s} single {fmt_time(r['single_s'])}, chain/step "
                f"{fmt_time(r['chain_per_step_s'])}, scan/step {fmt_time(r['scan_per_step_s'])}",
                file=sys.stderr,
                flush=True,
            )
    return rows


def run_grad(batch, repeats, use_jaxlie, dtype=np.float32) -> list[dict]:
    data = {k: jnp.asarray(x.astype(dtype)) for k, x in make_inputs(batch, seed=5).items()}
    w = 0.3 * data["w"]
    losses = {
        "so3jax (matrix)": (lambda w, R: jnp.sum(so3.log(so3.compose(R, so3.exp(w)))), data["R1"]),
        "so3jax (quaternion)": (
            lambda w, q: jnp.sum(Q.to_rotvec(Q.multiply(q, Q.from_rotvec(w)))),
            data["q1"],
        ),
    }
    if use_jaxlie:
        losses["jaxlie"] = (lambda w, q: jnp.sum((SO3(q) @ SO3.exp(w)).log()), data["q1"])
    contenders = []
    for name, (loss, other) in losses.items():
        contenders += [
            Contender(f"{name}|value", loss, (w, other)),
            Contender(f"{name}|grad", jax.grad(loss), (w, other)),
        ]
    res = race(contenders, repeats)
    rows = []
    for name in losses:
        value, grad = res[f"{name}|value"], res[f"{name}|grad"]
        rows.append(
            {
                "contender": name,
                "batch": batch,
                "dtype": np.dtype(dtype).name,
                "value_s": value.median_s,
                "grad_s": grad.median_s,
                "grad_compile_s": grad.compile_s,
            }
        )
    return rows


# ---------------------------------------------------------------------------
# Report
# ---------------------------------------------------------------------------


def _ratio(a, b):
    return a / b if a is not None and b is not None and np.isfinite(a) and b > 0 else None


def ops_table(rows: list[dict], n: int, dtype: str) -> str:
    body = []
    for r in rows:
        if r["n"] != n or r["dtype"] != dtype:
            continue
        s = r["so3jax_s"]
        note = f" ({r['jaxlie_note']})" if r.get("jaxlie_note") else ""
        out_dtype = r.get("jaxlie_out_dtype")
        if out_dtype and out_dtype != dtype:
            note += f" [returns {out_dtype}]"
        body.append(
            [
                r["job"] + note,
                fmt_time(s),
                fmt_time(r.get("jaxlie_s")),
                fmt_time(r.get("scipy_s")),
                fmt_time(r.get("copy_s")),
                fmt_ratio(_ratio(r.get("jaxlie_s"), s)),
                fmt_ratio(_ratio(r.get("scipy_s"), s)),
                fmt_ratio(_ratio(s, r.get("copy_s"))),
            ]
        )
    header = [
        "job",
        "so3jax",
        "jaxlie",
        "scipy (f64)",
        "copy bound",
        "jaxlie / so3jax",
        "scipy / so3jax",
        "so3jax / copy",
    ]
    return markdown_table(header, body)


def compile_table(rows: list[dict], n: int, dtype: str) -> str:
    body = []
    for r in rows:
        if r["n"] != n or r["dtype"] != dtype:
            continue
        s, j = r["so3jax_compile_s"], r.get("jaxlie_compile_s")
        body.append([r["job"], fmt_time(s), fmt_time(j), fmt_ratio(_ratio(j, s))])
    return markdown_table(["job", "so3jax compile", "jaxlie compile", "jaxlie / so3jax"], body)


def chain_table(rows: list[dict]) -> str:
    body = [
        [
            r["op"],
            r["contender"],
            fmt_time(r["single_s"]),
            fmt_time(r["chain_per_step_s"]),
            fmt_ratio(r["chain_per_step_s"] / r["single_s"]),
            fmt_time(r["scan_per_step_s"]),
            fmt_ratio(r["scan_per_step_s"] / r["single_s"]),
            fmt_time(r["chain_compile_s"]),
        ]
        for r in rows
    ]
    n, L, S = rows[0]["batch"], rows[0]["chain_len"], rows[0]["scan_len"]
    header = [
        "op",
        "contender",
        f"1 call (batch {n})",
        f"{L}-chain per step",
        "chain / call",
        f"scan({S}) per step",
        "scan / call",
        "chain compile",
    ]
    return markdown_table(header, body)


def grad_table(rows: list[dict]) -> str:
    base = rows[0]["grad_s"]
    body = [
        [
            r["contender"],
            fmt_time(r["value_s"]),
            fmt_time(r["grad_s"]),
            fmt_ratio(r["grad_s"] / r["value_s"]),
            fmt_ratio(r["grad_s"] / base),
            fmt_time(r["grad_compile_s"]),
        ]
        for r in rows
    ]
    header = ["contender", "value", "grad", "grad / value", "grad / so3jax", "grad compile"]
    return markdown_table(header, body)


def targets(rows: list[dict], chains: list[dict], n: int, n_compile: int) -> list[str]:
    """The targets of the benchmark, each with its measured ratio."""
    lines = []
    f32 = [r for r in rows if r["n"] == n and r["dtype"] == "float32"]
    for r in f32:
        s = r["so3jax_s"]
        jl, sp, cp = _ratio(r.get("jaxlie_s"), s), _ratio(r.get("scipy_s"), s), None
        cp = _ratio(s, r.get("copy_s"))
        parts = []
        if jl is not None:
            need = 3.0 if r["job"].startswith(("compose", "apply")) else 1.0
            parts.append(
                f"jaxlie/so3jax {jl:.2f} (>= {need:g}: {'met' if jl >= need else 'MISSED'})"
            )
        if sp is not None:
            parts.append(f"scipy/so3jax {sp:.1f} (>= 5: {'met' if sp >= 5 else 'MISSED'})")
        if cp is not None and r["job"].startswith(("compose", "apply")):
            parts.append(f"so3jax/copy {cp:.2f} (<= 2: {'met' if cp <= 2 else 'MISSED'})")
        elif cp is not None:
            parts.append(f"so3jax/copy {cp:.2f}")
        lines.append(f"- {r['job']}: " + "; ".join(parts))
    for r in rows:
        if r["n"] != n_compile or r["dtype"] != "float32" or "jaxlie_compile_s" not in r:
            continue
        ratio = r["jaxlie_compile_s"] / r["so3jax_compile_s"]
        lines.append(
            f"- compile {r['job']} (n={r['n']}): jaxlie/so3jax {ratio:.2f} "
            f"(>= 1: {'met' if ratio >= 1 else 'MISSED'})"
        )
    for c in chains:
        for kind in ("chain", "scan"):
            ratio = c[f"{kind}_per_step_s"] / c["single_s"]
            lines.append(
                f"- {kind} {c['op']} {c['contender']}: per step / one call {ratio:.2f} "
                f"(<= 1: {'met' if ratio <= 1 else 'MISSED'})"
            )
    return lines


def main(argv: list[str] | None = None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="tiny sizes, 3 repeats: seconds")
    parser.add_argument("--sizes", default="1,1000,1000000", help="comma-separated batch sizes")
    parser.add_argument("--dtypes", default="float32,float64")
    parser.add_argument("--repeats", type=int, default=7)
    parser.add_argument("--chain-batch", type=int, default=10_000)
    parser.add_argument("--chain-len", type=int, default=50)
    parser.add_argument("--scan-len", type=int, default=1000)
    parser.add_argument("--grad-batch", type=int, default=1_000_000)
    parser.add_argument("--jobs", default="", help="only jobs whose name contains this")
    parser.add_argument("--no-jaxlie", action="store_true")
    parser.add_argument("--no-scipy", action="store_true")
    parser.add_argument("--skip-chains", action="store_true")
    parser.add_argument(
        "--json",
        default=str(Path(__file__).resolve().parent / "results" / "bench_ops.json"),
        help="where to write the raw numbers",
    )
    args = parser.parse_args(argv)
    if args.quick:
        args.sizes, args.dtypes, args.repeats = "100", "float32", 2
        args.chain_batch, args.chain_len, args.scan_len, args.grad_batch = 100, 4, 20, 100
        chain_ops = ["compose"]
    else:
        chain_ops = None
    sizes = [int(float(s)) for s in args.sizes.split(",")]
    dtypes = [np.dtype(d) for d in args.dtypes.split(",")]
    use_jaxlie, use_scipy = jaxlie is not None and not args.no_jaxlie, not args.no_scipy
    jobs = [j for j in JOBS if args.jobs in j.name]

    info = machine_info()
    print(f"machine: {machine_line(info)}", file=sys.stderr)
    check_pairings(jobs, use_jaxlie, use_scipy)
    rows = run_ops(jobs, sizes, dtypes, args.repeats, use_jaxlie, use_scipy)
    chains, grads = [], []
    if not args.skip_chains:
        chains = run_chains(
            args.chain_batch, args.chain_len, args.scan_len, args.repeats, use_jaxlie, chain_ops
        )
        grads = run_grad(args.grad_batch, args.repeats, use_jaxlie)
    result = {
        "machine": info,
        "command": "python benchmarks/bench_ops.py "
        + " ".join(sys.argv[1:] if argv is None else argv),
        "repeats": args.repeats,
        "ops": rows,
        "chains": chains,
        "grad": grads,
    }
    write_json(args.json, result)

    print(f"Machine: {machine_line(info)}. Median of {args.repeats} round-robin repeats.\n")
    for dtype in dtypes:
        for n in sizes:
            print(f"### batch {n}, {dtype.name}\n")
            print(ops_table(rows, n, dtype.name) + "\n")
    n_compile = sizes[min(1, len(sizes) - 1)]
    print(f"### jit compile time (lower + compile), batch {n_compile}, float32\n")
    print(compile_table(rows, n_compile, "float32") + "\n")
    if chains:
        print("### chains and scan (float32)\n")
        print(chain_table(chains) + "\n")
        print(f"### gradient of sum(log(compose(R, exp(w)))), batch {args.grad_batch}, float32\n")
        print(grad_table(grads) + "\n")
    print("### targets\n")
    print("\n".join(targets(rows, chains, max(sizes), n_compile)))
    print(f"\nraw numbers: {args.json}")
    return result


if __name__ == "__main__":
    main()
