"""Quaternion kernels side by side: so3jax.quat, jaxlie's SO3, scipy's Rotation, the copy bound.

Every op runs at one batch size in float32 under ``jax.jit``; compile time and
steady-state time are reported separately. Contenders are timed round-robin (one
call each per round) so that a noisy, shared machine hits them alike; the table
gives medians over rounds and the ratios of medians.

The copy bound of an op is a jitted ``a + b`` that reads and writes the same bytes
(for multiply: two (N, 4) inputs, one (N, 4) output): a memory-bound kernel cannot
beat it by much.

``--accuracy`` (run on its own, with x64 on) prints the worst errors against scipy
float64 on random rotations and an edge corpus, for float32 and float64 inputs.

``--forms`` also times the candidate formulas for multiply and apply, alone and
chained 20 deep inside one jit (the XLA fusion trap), which is how the library's
forms were chosen.

    python benchmarks/bench_quat.py            # batch 1e6, 7 rounds
    python benchmarks/bench_quat.py --quick    # batch 1e4, 3 rounds: seconds
    python benchmarks/bench_quat.py --accuracy
"""

from __future__ import annotations

import argparse
import statistics
import time
from collections.abc import Callable

import jax
import jax.numpy as jnp
import numpy as np

import so3jax as so3

Q = so3.quat


def _block(x):
    return jax.block_until_ready(x)


def _compile(fn: Callable, *args) -> tuple[Callable, float]:
    start = time.perf_counter()
    compiled = jax.jit(fn).lower(*args).compile()
    return compiled, time.perf_counter() - start


def _time_once(fn: Callable, *args) -> float:
    start = time.perf_counter()
    _block(fn(*args))
    return time.perf_counter() - start


def race(contenders: dict[str, tuple[Callable, tuple, bool]], rounds: int) -> dict:
    """Median seconds per call of each contender, plus compile time for the jitted ones."""
    ready, compile_s = {}, {}
    for name, (fn, args, jitted) in contenders.items():
        if jitted:
            fn, compile_s[name] = _compile(fn, *args)
        _block(fn(*args))  # warm-up
        ready[name] = (fn, args)
    times = {name: [] for name in ready}
    for _ in range(rounds):
        for name, (fn, args) in ready.items():
            times[name].append(_time_once(fn, *args))
    return {
        name: (statistics.median(ts), compile_s.get(name, float("nan")))
        for name, ts in times.items()
    }


def report(title: str, results: dict, ours: str = "so3jax", bound: str | None = "copy") -> None:
    base = results[ours][0]
    print(f"\n{title}")
    print(f"  {'contender':34s} {'median ms':>10s} {'compile s':>10s} {'x so3jax':>9s}")
    for name, (med, comp) in results.items():
        comp_s = "" if np.isnan(comp) else f"{comp:10.2f}"
        print(f"  {name:34s} {1e3 * med:10.3f} {comp_s:>10s} {med / base:9.2f}")
    if bound is not None and bound in results:
        print(f"  so3jax / copy bound: {base / results[bound][0]:.2f}")


# ---------------------------------------------------------------------------
# Candidate forms (for --forms)
# ---------------------------------------------------------------------------


def mul_explicit(p, q):
    pw, px, py, pz = p[..., 0], p[..., 1], p[..., 2], p[..., 3]
    qw, qx, qy, qz = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    return jnp.stack(
        [
            pw * qw - px * qx - py * qy - pz * qz,
            pw * qx + px * qw + py * qz - pz * qy,
            pw * qy - px * qz + py * qw + pz * qx,
            pw * qz + px * qy - py * qx + pz * qw,
        ],
        axis=-1,
    )


def mul_output_barrier(p, q):
    return jax.lax.optimization_barrier(mul_explicit(p, q))


def mul_matrix(p, q):
    """The 4x4 left-multiplication matrix L(p) applied with einsum."""
    pw, px, py, pz = p[..., 0], p[..., 1], p[..., 2], p[..., 3]
    L = jnp.stack(
        [
            jnp.stack([pw, -px, -py, -pz], -1),
            jnp.stack([px, pw, -pz, py], -1),
            jnp.stack([py, pz, pw, -px], -1),
            jnp.stack([pz, -py, px, pw], -1),
        ],
        -2,
    )
    return jnp.einsum("...ij,...j->...i", L, q)


def _cross(a, b):
    ax, ay, az = a[..., 0], a[..., 1], a[..., 2]
    bx, by, bz = b[..., 0], b[..., 1], b[..., 2]
    return jnp.stack([ay * bz - az * by, az * bx - ax * bz, ax * by - ay * bx], axis=-1)


def apply_unit_no_barrier(q, v):
    """v + w t + u x t, t = 2 u x v (unit q), no barrier."""
    w, u = q[..., :1], q[..., 1:]
    t = 2.0 * _cross(u, v)
    return v + w * t + _cross(u, t)


def apply_seed(q, v):
    """(q0^2 - |u|^2) v + 2 (u.v) u + 2 q0 (u x v), the seed lecture's form (unit q)."""
    w, u = q[..., :1], q[..., 1:]
    uu = jnp.sum(u * u, -1, keepdims=True)
    uv = jnp.sum(u * v, -1, keepdims=True)
    return (w * w - uu) * v + 2.0 * uv * u + 2.0 * w * _cross(u, v)


def apply_two_products(q, v):
    """q (0, v) q*, two Hamilton products."""
    pure = jnp.concatenate([jnp.zeros_like(v[..., :1]), v], -1)
    conj = jnp.concatenate([q[..., :1], -q[..., 1:]], -1)
    return mul_explicit(mul_explicit(q, pure), conj)[..., 1:]


def apply_matrix(q, v):
    return jnp.einsum("...ij,...j->...i", Q.to_matrix(q), v)


def _chain_mul(f, n):
    def chain(p, q):
        for _ in range(n):
            p = f(p, q)
        return p

    return chain


def _chain_apply(f, n):
    def chain(q, v):
        for _ in range(n):
            v = f(q, v)
        return v

    return chain


def run_forms(n: int, chain_n: int, chain_batch: int, rounds: int) -> None:
    key = jax.random.key(1)
    p = Q.random(key, (n,), jnp.float32)
    q = Q.random(jax.random.key(2), (n,), jnp.float32)
    v = jax.random.normal(jax.random.key(3), (n, 3), jnp.float32)
    mul_forms = {
        "so3jax (explicit, input barrier)": Q.multiply,
        "explicit, no barrier": mul_explicit,
        "explicit, output barrier": mul_output_barrier,
        "4x4 matrix einsum": mul_matrix,
    }
    apply_forms = {
        "so3jax (v + w t + u x t, 2/|q|^2)": Q.apply,
        "v + w t + u x t, unit, no barrier": apply_unit_no_barrier,
        "seed form (q0^2-|u|^2) v + ...": apply_seed,
        "two Hamilton products": apply_two_products,
        "to_matrix(q) @ v": apply_matrix,
    }
    ref = mul_explicit(p, q)
    for name, f in mul_forms.items():
        err = float(jnp.max(jnp.abs(jax.jit(f)(p, q) - ref)))
        assert err < 1e-5, (name, err)
    contenders = {name: (f, (p, q), True) for name, f in mul_forms.items()}
    contenders["copy"] = (lambda a, b: a + b, (p, q), True)
    report(f"multiply forms, batch {n}", race(contenders, rounds), ours=next(iter(mul_forms)))
    contenders = {name: (f, (q, v), True) for name, f in apply_forms.items()}
    contenders["copy"] = (lambda a, b: b + a[..., :3], (q, v), True)
    report(f"apply forms, batch {n}", race(contenders, rounds), ours=next(iter(apply_forms)))

    pc, qc, vc = p[:chain_batch], q[:chain_batch], v[:chain_batch]
    contenders = {name: (_chain_mul(f, chain_n), (pc, qc), True) for name, f in mul_forms.items()}
    report(
        f"multiply forms chained {chain_n} deep in one jit, batch {chain_batch}",
        race(contenders, rounds),
        ours=next(iter(mul_forms)),
        bound=None,
    )
    # Two Hamilton products fall into the fusion trap (seconds per call at depth 20).
    contenders = {
        name: (_chain_apply(f, chain_n), (qc, vc), True)
        for name, f in apply_forms.items()
        if f is not apply_two_products
    }
    report(
        f"apply forms chained {chain_n} deep in one jit, batch {chain_batch}",
        race(contenders, rounds),
        ours=next(iter(apply_forms)),
        bound=None,
    )


# ---------------------------------------------------------------------------
# Peers
# ---------------------------------------------------------------------------


def run_peers(n: int, chain_batch: int, rounds: int, with_scipy: bool) -> None:
    import jaxlie
    from scipy.spatial.transform import Rotation

    SO3 = jaxlie.SO3
    p = Q.random(jax.random.key(1), (n,), jnp.float32)
    q = Q.random(jax.random.key(2), (n,), jnp.float32)
    v = jax.random.normal(jax.random.key(3), (n, 3), jnp.float32)
    t = jax.random.uniform(jax.random.key(4), (n,), jnp.float32)
    R = jax.jit(Q.to_matrix)(q)
    _block((p, q, v, t, R))
    if with_scipy:
        sp_p = Rotation.from_quat(np.asarray(p), scalar_first=True)
        sp_q = Rotation.from_quat(np.asarray(q), scalar_first=True)
        v_np, t_np, R_np = np.asarray(v), np.asarray(t), np.asarray(R)

    def sp(name, fn, *args):
        return {f"scipy {name}": (fn, args, False)} if with_scipy else {}

    def jaxlie_slerp(a, b, s):
        a, b = SO3(a), SO3(b)
        return (a @ SO3.exp(s[..., None] * (a.inverse() @ b).log())).wxyz

    ops = {
        "multiply": {
            "so3jax": (Q.multiply, (p, q), True),
            "jaxlie SO3 @ SO3": (lambda a, b: (SO3(a) @ SO3(b)).wxyz, (p, q), True),
            **sp("Rotation * Rotation", lambda a, b: a * b, *((sp_p, sp_q) if with_scipy else ())),
            "copy": (lambda a, b: a + b, (p, q), True),
        },
        "apply": {
            "so3jax": (Q.apply, (q, v), True),
            "jaxlie SO3 @ v": (lambda a, x: SO3(a) @ x, (q, v), True),
            **sp("Rotation.apply", lambda r, x: r.apply(x), *((sp_q, v_np) if with_scipy else ())),
            "copy": (lambda a, x: x + a[..., :3], (q, v), True),
        },
        "to_matrix": {
            "so3jax": (Q.to_matrix, (q,), True),
            "jaxlie as_matrix": (lambda a: SO3(a).as_matrix(), (q,), True),
            **sp("Rotation.as_matrix", lambda r: r.as_matrix(), *((sp_q,) if with_scipy else ())),
        },
        "from_matrix": {
            "so3jax": (Q.from_matrix, (R,), True),
            "jaxlie SO3.from_matrix": (lambda m: SO3.from_matrix(m).wxyz, (R,), True),
            **sp(
                "Rotation.from_matrix(assume_valid)",
                lambda m: Rotation.from_matrix(m, assume_valid=True),
                *((R_np,) if with_scipy else ()),
            ),
        },
        "slerp": {
            "so3jax": (Q.slerp, (p, q, t), True),
            "jaxlie a @ exp(t log(a^-1 b))": (jaxlie_slerp, (p, q, t), True),
            **sp(
                "r0 * from_rotvec(t (r0^-1 r1).as_rotvec())",
                lambda a, b, s: a * Rotation.from_rotvec(s[:, None] * (a.inv() * b).as_rotvec()),
                *((sp_p, sp_q, t_np) if with_scipy else ()),
            ),
            "copy": (lambda a, b, s: a + b * s[:, None], (p, q, t), True),
        },
    }
    for op, contenders in ops.items():
        report(f"{op}, batch {n}, float32", race(contenders, rounds))

    # A chain of 50 multiplies inside one jit (the XLA fusion trap).
    pc, qc = p[:chain_batch], q[:chain_batch]
    contenders = {
        "so3jax": (_chain_mul(Q.multiply, 50), (pc, qc), True),
        "jaxlie": (_chain_mul(lambda a, b: (SO3(a) @ SO3(b)).wxyz, 50), (pc, qc), True),
    }
    report(f"50 multiplies chained in one jit, batch {chain_batch}", race(contenders, rounds))

    def grad_of(chain):
        return jax.grad(lambda a, b: jnp.sum(chain(a, b)[..., 0]))

    def scan_of(f):
        def scanned(a, b):
            return jax.lax.scan(lambda x, _: (f(x, b), None), a, None, length=50)[0]

        return scanned

    jaxlie_mul = lambda a, b: (SO3(a) @ SO3(b)).wxyz  # noqa: E731
    contenders = {
        "so3jax": (grad_of(_chain_mul(Q.multiply, 50)), (pc, qc), True),
        "jaxlie": (grad_of(_chain_mul(jaxlie_mul, 50)), (pc, qc), True),
    }
    report(f"gradient of the 50-multiply chain, batch {chain_batch}", race(contenders, rounds))
    contenders = {
        "so3jax": (scan_of(Q.multiply), (pc, qc), True),
        "jaxlie": (scan_of(jaxlie_mul), (pc, qc), True),
    }
    report(f"50 multiplies in lax.scan, batch {chain_batch}", race(contenders, rounds))


# ---------------------------------------------------------------------------
# Accuracy against scipy float64 (--accuracy)
# ---------------------------------------------------------------------------


def _edge_quats() -> np.ndarray:
    from scipy.spatial.transform import Rotation

    angles = [0.0, 1e-12, 1e-8, 1e-4, 1.0, np.pi - 1e-2, np.pi - 1e-4, np.pi - 1e-6, np.pi]
    axes = np.concatenate([np.eye(3), Rotation.random(3, random_state=0).as_rotvec()])
    axes /= np.linalg.norm(axes, axis=-1, keepdims=True)
    w = (np.asarray(angles)[:, None, None] * axes[None]).reshape(-1, 3)
    q = Rotation.from_rotvec(w).as_quat(scalar_first=True)
    extra = np.array([[1e-12, 0, 1, 0], [1e-12, 1, 2, 3], [-1, 1e-8, 0, 0], [-1, 1e-12, 0, 0]])
    extra = extra / np.linalg.norm(extra, axis=-1, keepdims=True)
    q = np.concatenate([q, extra])
    return np.concatenate([q, -q])


def run_accuracy(n: int) -> None:
    from scipy.spatial.transform import Rotation

    def rot(q):
        return Rotation.from_quat(np.array(q, np.float64), scalar_first=True)

    def sign_blind(a, b):
        return np.minimum(np.abs(a - b).max(-1), np.abs(a + b).max(-1)).max()

    edge = _edge_quats()
    base = np.concatenate([Rotation.random(n, random_state=1).as_quat(scalar_first=True), edge])
    other = Rotation.random(len(base), random_state=2).as_quat(scalar_first=True)
    vec = np.random.default_rng(3).normal(size=(len(base), 3))
    t = np.random.default_rng(4).uniform(-0.5, 1.5, size=len(base))
    print(f"worst errors against scipy float64, {n} random rotations + {len(edge)} edge cases")
    print(f"  {'function':40s} {'float32':>10s} {'float64':>10s}")
    rows: dict[str, list[float]] = {}
    for dtype in (np.float32, np.float64):
        q = base.astype(dtype)
        p = other.astype(dtype)
        v = vec.astype(dtype)
        tt = t.astype(dtype)
        q64, p64, v64, t64 = (x.astype(np.float64) for x in (q, p, v, tt))
        R = rot(q64).as_matrix().astype(dtype)
        R64 = R.astype(np.float64)
        err = {}
        err["to_matrix (max entry)"] = np.abs(np.array(Q.to_matrix(q)) - rot(q64).as_matrix()).max()
        err["from_matrix (sign-blind, max entry)"] = sign_blind(
            np.array(Q.from_matrix(R), np.float64),
            Rotation.from_matrix(R64).as_quat(scalar_first=True),
        )
        w64 = rot(q64).as_rotvec().astype(dtype)
        err["from_rotvec (max entry)"] = np.abs(
            np.array(Q.from_rotvec(w64), np.float64)
            - Rotation.from_rotvec(w64.astype(np.float64)).as_quat(scalar_first=True)
        ).max()
        got = np.array(Q.to_rotvec(q), np.float64)
        err["to_rotvec (angle of residual rotation, rad)"] = (
            (Rotation.from_rotvec(got).inv() * rot(q64)).magnitude().max()
        )
        err["apply (|error| / |v|)"] = (
            np.abs(np.array(Q.apply(q, v), np.float64) - rot(q64).apply(v64)).max(-1)
            / np.linalg.norm(v64, axis=-1)
        ).max()
        prod = np.array(Q.multiply(q, p), np.float64)
        err["multiply (sign-blind, max entry)"] = sign_blind(
            prod, (rot(q64) * rot(p64)).as_quat(scalar_first=True)
        )
        s = np.array(Q.slerp(q, p, tt), np.float64)
        ref = rot(q64) * Rotation.from_rotvec(
            t64[:, None] * (rot(q64).inv() * rot(p64)).as_rotvec()
        )
        err["slerp (angle to closed form, rad)"] = (rot(s).inv() * ref).magnitude().max()
        d = np.array(Q.distance(q, p), np.float64)
        err["distance (rad)"] = np.abs(d - (rot(q64).inv() * rot(p64)).magnitude()).max()
        for name, e in err.items():
            rows.setdefault(name, []).append(float(e))
    for name, (e32, e64) in rows.items():
        print(f"  {name:40s} {e32:10.2e} {e64:10.2e}")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="batch 1e4, 3 rounds")
    parser.add_argument("--batch", type=int, default=1_000_000)
    parser.add_argument("--rounds", type=int, default=7)
    parser.add_argument("--chain-batch", type=int, default=100_000)
    parser.add_argument("--forms", action="store_true", help="also time candidate formulas")
    parser.add_argument("--no-scipy", action="store_true")
    parser.add_argument("--accuracy", action="store_true", help="errors against scipy only")
    args = parser.parse_args()
    if args.accuracy:
        jax.config.update("jax_enable_x64", True)
        run_accuracy(10_000 if args.quick else 100_000)
        return
    if args.quick:
        args.batch, args.rounds, args.chain_batch = 10_000, 3, 1_000
    print(f"jax {jax.__version__} on {jax.devices()[0].device_kind}; x64 {jax.config.x64_enabled}")
    run_peers(args.batch, args.chain_batch, args.rounds, not args.no_scipy)
    if args.forms:
        run_forms(args.batch, 20, args.chain_batch // 10, args.rounds)


if __name__ == "__main__":
    main()
