"""Bounded fuzz test of every public array function: shapes, dtypes and awkward values.

Each call either raises a ``ValueError`` naming the function (``so3jax.<name>:``) or
returns leaves of the documented shape and dtype. Finite, moderate input gives finite
output for the functions defined on every such input; the others may give NaN off their
domain. A bad batch element never spoils another one.
"""

from __future__ import annotations

from dataclasses import dataclass

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation
from test_transforms import CASES

import so3jax as so3
from so3jax import euler, mrp, quat

SPECIAL = [0.0, 1e-30, -1e-30, 1e30, np.pi, np.pi - 1e-7, 2 * np.pi, 1e6, np.nan, np.inf, -np.inf]
MODERATE = 1e6  # finite input up to this size must give finite output where the function is total

# Few batch shapes: every new shape compiles again.
BATCHES = [(), (2,), (0,), (2, 3)]
DTYPES = [np.float32, np.float64, jnp.float16, jnp.bfloat16, np.int32, np.complex64]
MODES = ["ok", "ok", "ok", "trailing", "ndim", "batch"]
N_MEAN = 3  # samples per mean
N_PAIR = 4  # pairs per alignment
DAVENPORT_AXES = np.array([[2.0, 0.0, 0.0], [0.0, 1.0, 0.0], [1.0, 0.0, 1.0]])


# --------------------------------------------------------------------------- valid values


def _rot(rng, batch):
    n = int(np.prod(batch, dtype=int))
    R = Rotation.random(max(n, 1), rng=rng).as_matrix()[:n]
    return R.reshape(*batch, 3, 3)


def _rots(rng, batch):
    return _rot(rng, (*batch, N_MEAN))


def _vec(rng, batch):
    return rng.normal(size=(*batch, 3))


def _quat(rng, batch):
    return rng.normal(size=(*batch, 4))


def _angle(rng, batch):
    return rng.uniform(-3, 3, size=batch)


def _unit_interval(rng, batch):
    return rng.uniform(0, 1, size=batch)


def _mat(rng, batch):
    return rng.normal(size=(*batch, 3, 3))


def _six(rng, batch):
    return rng.normal(size=(*batch, 6))


def _mrp(rng, batch):
    return 0.5 * rng.normal(size=(*batch, 3))


def _pts(rng, batch):
    return rng.normal(size=(*batch, N_PAIR, 3))


def _mean_weights(rng, batch):
    return rng.uniform(0.5, 2.0, size=(*batch, N_MEAN))


def _pair_weights(rng, batch):
    return rng.uniform(0.5, 2.0, size=(*batch, N_PAIR))


@dataclass(frozen=True)
class Case:
    """A public function, its argument makers and core shapes, its output leaves.

    ``out`` lists the core shape of each output leaf (``None`` for a boolean leaf given
    by its batch shape alone); ``total`` marks functions with finite output for every
    finite input of moderate size (the others only for their valid input).
    """

    fn: object
    makers: list
    cores: list
    out: list
    total: bool
    bool_out: bool = False


def _c(fn, makers, cores, out, total, bool_out=False):
    return Case(fn, makers, cores, out, total, bool_out)


# Core functions of so3jax, reusing the argument table of test_transforms.
_MAKERS = {"_rot": _rot, "_vec": _vec, "_angle": _angle, "_mat": _mat}
_OUT = {
    "hat": [(3, 3)], "vee": [(3,)], "exp": [(3, 3)], "log": [(3,)], "inverse": [(3, 3)],
    "compose": [(3, 3)], "apply": [(3,)], "between": [(3, 3)], "adjoint": [(3, 3)],
    "rplus": [(3, 3)], "rminus": [(3,)], "lplus": [(3, 3)], "lminus": [(3,)],
    "right_jacobian": [(3, 3)], "left_jacobian": [(3, 3)],
    "right_jacobian_inverse": [(3, 3)], "left_jacobian_inverse": [(3, 3)],
    "apply_jacobian": [(3, 3)], "distance": [()], "slerp": [(3, 3)], "rx": [(3, 3)],
    "ry": [(3, 3)], "rz": [(3, 3)], "from_axis_angle": [(3, 3)],
    "to_axis_angle": [(3,), ()], "project": [(3, 3)], "is_rotation": [()],
}  # fmt: skip
_TOTAL = {
    "hat", "vee", "exp", "inverse", "compose", "apply", "between", "adjoint", "rplus",
    "lplus", "right_jacobian", "left_jacobian", "apply_jacobian", "rx", "ry", "rz",
    "is_rotation",
}  # fmt: skip

TABLE: dict[str, Case] = {}
for _name, (_fn, _makers, _cores) in CASES.items():
    _mk = [_MAKERS[m.__name__] for m in _makers]
    if _name == "slerp":
        _mk[2] = _unit_interval
    TABLE[_name] = _c(_fn, _mk, _cores, _OUT[_name], _name in _TOTAL, _name == "is_rotation")

TABLE.update(
    {
        # Quaternions.
        "quat.apply": _c(quat.apply, [_quat, _vec], [(4,), (3,)], [(3,)], False),
        "quat.canonicalize": _c(quat.canonicalize, [_quat], [(4,)], [(4,)], True),
        "quat.conjugate": _c(quat.conjugate, [_quat], [(4,)], [(4,)], True),
        "quat.distance": _c(quat.distance, [_quat, _quat], [(4,), (4,)], [()], False),
        "quat.exp": _c(quat.exp, [_quat], [(4,)], [(4,)], False),  # e^w overflows
        "quat.from_matrix": _c(quat.from_matrix, [_rot], [(3, 3)], [(4,)], False),
        "quat.from_rotvec": _c(quat.from_rotvec, [_vec], [(3,)], [(4,)], True),
        "quat.from_xyzw": _c(quat.from_xyzw, [_quat], [(4,)], [(4,)], True),
        "quat.inverse": _c(quat.inverse, [_quat], [(4,)], [(4,)], False),
        "quat.log": _c(quat.log, [_quat], [(4,)], [(4,)], False),
        "quat.multiply": _c(quat.multiply, [_quat, _quat], [(4,), (4,)], [(4,)], True),
        "quat.norm": _c(quat.norm, [_quat], [(4,)], [()], True),
        "quat.normalize": _c(quat.normalize, [_quat], [(4,)], [(4,)], False),
        "quat.slerp": _c(
            quat.slerp, [_quat, _quat, _unit_interval], [(4,), (4,), ()], [(4,)], False
        ),
        "quat.to_matrix": _c(quat.to_matrix, [_quat], [(4,)], [(3, 3)], False),
        "quat.to_rotvec": _c(quat.to_rotvec, [_quat], [(4,)], [(3,)], False),
        "quat.to_xyzw": _c(quat.to_xyzw, [_quat], [(4,)], [(4,)], True),
        # Euler and Davenport angles, fixed sequences.
        **{
            f"euler.to_matrix[{seq}]": _c(
                lambda a, seq=seq: euler.to_matrix(a, seq), [_vec], [(3,)], [(3, 3)], True
            )
            for seq in ("XYZ", "zxz")
        },
        **{
            f"euler.from_matrix[{seq}]": _c(
                lambda R, seq=seq: euler.from_matrix(R, seq), [_rot], [(3, 3)], [(3,)], False
            )
            for seq in ("XYZ", "zxz")
        },
        **{
            f"euler.is_gimbal_locked[{seq}]": _c(
                lambda R, seq=seq: euler.is_gimbal_locked(R, seq),
                [_rot],
                [(3, 3)],
                [()],
                True,
                True,
            )  # fmt: skip
            for seq in ("XYZ", "zxz")
        },
        "euler.to_matrix_davenport": _c(
            lambda a: euler.to_matrix_davenport(a, DAVENPORT_AXES, "intrinsic"),
            [_vec],
            [(3,)],
            [(3, 3)],
            True,
        ),  # fmt: skip
        "euler.from_matrix_davenport": _c(
            lambda R: euler.from_matrix_davenport(R, DAVENPORT_AXES),
            [_rot],
            [(3, 3)],
            [(3,)],
            False,
        ),  # fmt: skip
        "euler.is_gimbal_locked_davenport": _c(
            lambda R: euler.is_gimbal_locked_davenport(R, DAVENPORT_AXES),
            [_rot],
            [(3, 3)],
            [()],
            True,
            True,
        ),  # fmt: skip
        # Modified Rodrigues parameters.
        "mrp.compose": _c(mrp.compose, [_mrp, _mrp], [(3,), (3,)], [(3,)], False),
        "mrp.from_matrix": _c(mrp.from_matrix, [_rot], [(3, 3)], [(3,)], False),
        "mrp.from_quat": _c(mrp.from_quat, [_quat], [(4,)], [(3,)], False),
        "mrp.from_rotvec": _c(mrp.from_rotvec, [_vec], [(3,)], [(3,)], False),
        "mrp.inverse": _c(mrp.inverse, [_mrp], [(3,)], [(3,)], True),
        "mrp.shadow": _c(mrp.shadow, [_mrp], [(3,)], [(3,)], False),  # 0 maps to infinity
        "mrp.to_matrix": _c(mrp.to_matrix, [_mrp], [(3,)], [(3, 3)], True),
        "mrp.to_quat": _c(mrp.to_quat, [_mrp], [(3,)], [(4,)], True),
        "mrp.to_rotvec": _c(mrp.to_rotvec, [_mrp], [(3,)], [(3,)], True),
        # 6D representation.
        "from_6d": _c(so3.from_6d, [_six], [(6,)], [(3, 3)], True),
        "to_6d": _c(so3.to_6d, [_rot], [(3, 3)], [(6,)], True),
        # Means over a sample axis.
        **{
            name: _c(getattr(so3, name), [_rots], [(N_MEAN, 3, 3)], [(3, 3)], False)
            for name in ("chordal_mean", "geodesic_mean", "geodesic_median")
        },
        "chordal_mean[weights]": _c(
            so3.chordal_mean,
            [_rots, _mean_weights],
            [(N_MEAN, 3, 3), (N_MEAN,)],
            [(3, 3)],
            False,
        ),  # fmt: skip
        # Paired vectors: finite for any finite data without weights (fixed answers for
        # rank-deficient data).
        "align_vectors": _c(so3.align_vectors, [_pts, _pts], [(N_PAIR, 3)] * 2, [(3, 3)], True),
        "align_vectors[weights]": _c(
            lambda a, b, w: so3.align_vectors(a, b, w, return_sensitivity=True),
            [_pts, _pts, _pair_weights],
            [(N_PAIR, 3), (N_PAIR, 3), (N_PAIR,)],
            [(3, 3), (3, 3)],
            False,
        ),  # fmt: skip
        "align_vectors_rmsd": _c(
            so3.align_vectors_rmsd, [_pts, _pts], [(N_PAIR, 3)] * 2, [(3, 3), ()], True
        ),
        "umeyama": _c(so3.umeyama, [_pts, _pts], [(N_PAIR, 3)] * 2, [(), (3, 3), (3,)], True),
        "umeyama[weights]": _c(
            so3.umeyama,
            [_pts, _pts, _pair_weights],
            [(N_PAIR, 3), (N_PAIR, 3), (N_PAIR,)],
            [(), (3, 3), (3,)],
            False,
        ),  # fmt: skip
    }
)
NAMES = sorted(TABLE)
HEAVY = [n for n in NAMES if n.startswith(("geodesic", "align", "umeyama", "chordal"))]
LIGHT = [n for n in NAMES if n not in HEAVY]
# The predicates (boolean out) also reject complex input: pinned apart below.
PREDICATES = {name for name, case in TABLE.items() if case.bool_out}

# One jit per function, created once, so compiles are cached across examples.
JITTED = {name: jax.jit(case.fn) for name, case in TABLE.items()}  # type: ignore[arg-type]


def public_name(name: str) -> str:
    """Table key -> the name in the error message (variants in brackets dropped)."""
    return name.split("[")[0]


# --------------------------------------------------------------------------- drawing


def _cast(x: np.ndarray, dtype) -> np.ndarray:
    dtype = np.dtype(dtype)
    if np.issubdtype(dtype, np.integer):
        # Integers: the finite values, rounded and clipped into range.
        x = np.where(np.isfinite(x), x, 0.0)
        return np.clip(np.round(2 * x), -(2**31), 2**31 - 1).astype(dtype)
    with np.errstate(over="ignore"):
        return x.astype(dtype)


def _sprinkle(x: np.ndarray, rng, k: int, pool) -> tuple[np.ndarray, bool]:
    """Put k values from pool at random positions of x; whether anything changed."""
    if k == 0 or x.size == 0:
        return x, False
    flat = x.reshape(-1).copy()
    idx = rng.integers(0, flat.size, size=k)
    flat[idx] = rng.choice(np.asarray(pool, dtype=float), size=k)
    return flat.reshape(x.shape), True


def _arg_batches(batch, n_args, rng):
    """Per-argument batch shapes broadcasting to ``batch``: as is, some axes 1, or fewer."""
    out = []
    for _ in range(n_args):
        kind = rng.integers(0, 4)
        if kind <= 1 or not batch:
            out.append(batch)
        elif kind == 2:
            out.append(tuple(1 if rng.random() < 0.5 else s for s in batch))
        else:
            out.append(batch[rng.integers(1, len(batch) + 1) :])
    return out


def _expected_dtype(dtype) -> np.dtype:
    dtype = np.dtype(dtype)
    return dtype if jnp.issubdtype(dtype, jnp.floating) else np.dtype(np.float64)


def _check_error(err: ValueError, name: str) -> None:
    prefix = f"so3jax.{public_name(name)}:"
    assert str(err).startswith(prefix), (name, str(err))


def _leaves(out):
    return jax.tree_util.tree_leaves(out)


_DRAWS = {
    "mode": st.sampled_from(MODES),
    "dtype": st.sampled_from(DTYPES),
    "batch": st.sampled_from(BATCHES),
    "n_special": st.sampled_from([0, 0, 1, 3]),
    "seed": st.integers(0, 2**32 - 1),
}


@pytest.mark.parametrize("name", LIGHT)
@settings(max_examples=4, deadline=None, derandomize=True, database=None)
@given(**_DRAWS)
def test_fuzz(name, mode, dtype, batch, n_special, seed):
    _fuzz_once(name, mode, dtype, batch, n_special, seed)


@pytest.mark.parametrize("name", HEAVY)
@settings(max_examples=3, deadline=None, derandomize=True, database=None)
@given(**_DRAWS)
def test_fuzz_heavy(name, mode, dtype, batch, n_special, seed):
    """The same, fewer examples: each new shape or dtype costs seconds of compiling."""
    _fuzz_once(name, mode, dtype, batch, n_special, seed)


def _fuzz_once(name, mode, dtype, batch, n_special, seed):
    case = TABLE[name]
    rng = np.random.default_rng(seed)
    n = len(case.cores)
    shaped = [k for k, core in enumerate(case.cores) if core]
    if (mode in ("trailing", "ndim") and not shaped) or (mode == "batch" and n < 2):
        mode = "ok"
    target = int(rng.choice(shaped)) if shaped else -1
    batches = _arg_batches(batch, n, rng)
    if mode == "ndim":
        batches = [()] * n
    if mode == "batch":
        i, j = rng.choice(n, size=2, replace=False)
        batches = [(2,) if k == i else (3,) if k == j else () for k in range(n)]
    args, touched = [], False
    for k, (maker, b) in enumerate(zip(case.makers, batches, strict=True)):
        x = np.asarray(maker(rng, b), dtype=float)
        x, changed = _sprinkle(x, rng, n_special, SPECIAL)
        touched |= changed
        if mode == "trailing" and k == target:
            x = np.concatenate([x, x[..., :1]], axis=-1)  # last core axis one too long
        if mode == "ndim" and k == target:
            x = x.reshape(-1, *case.cores[k][1:])[0]  # one core axis too few
        args.append(_cast(x, dtype))
    complex_in = np.dtype(dtype) == np.complex64
    expect_error = mode != "ok" or complex_in
    for call in (case.fn, JITTED[name]) if expect_error else (JITTED[name],):
        try:
            out = call(*args)  # type: ignore[operator]
        except ValueError as err:
            assert expect_error, (name, str(err))
            _check_error(err, name)
            continue
        assert not expect_error, (name, mode, dtype, [a.shape for a in args])
        _check_result(name, case, out, args, batches, dtype, touched)


def _check_result(name, case, out, args, batches, dtype, touched):
    leaves = _leaves(out)
    assert len(leaves) == len(case.out), name
    out_batch = np.broadcast_shapes(*batches)
    floats = [np.asarray(a, np.float64) for a in args]
    finite_in = all(np.all(np.isfinite(a)) for a in floats)
    moderate = finite_in and all(np.all(np.abs(a) <= MODERATE) for a in floats)
    is_int = np.issubdtype(np.dtype(dtype), np.integer)
    # Finite output is due for moderate input (total functions) or untouched valid input.
    strict = moderate and (case.total or (not touched and not is_int))
    for leaf, core in zip(leaves, case.out, strict=True):
        assert leaf.shape == (*out_batch, *core), (name, leaf.shape, out_batch, core)
        if case.bool_out:
            assert leaf.dtype == np.bool_, (name, leaf.dtype)
            continue
        assert leaf.dtype == _expected_dtype(dtype), (name, leaf.dtype, dtype)
        if strict:
            values = np.asarray(leaf, np.float64)
            assert np.all(np.isfinite(values)), (name, dtype, floats, values)


# --------------------------------------------------------------------------- isolation


@pytest.mark.parametrize("name", NAMES)
@settings(max_examples=3, deadline=None, derandomize=True, database=None)
@given(
    bad=st.lists(st.sampled_from([np.nan, np.inf, -np.inf]), min_size=1, max_size=3),
    extra=st.sampled_from([0, 2]),
    seed=st.integers(0, 2**32 - 1),
)
def test_a_bad_batch_element_stays_in_its_element(name, bad, extra, seed):
    """Batch of two: element 1 gets NaN/Inf (and other special values), element 0 is
    valid and must come out finite. float32 only, to compile once per function."""
    dtype = np.float32
    case = TABLE[name]
    rng = np.random.default_rng(seed)
    k_bad = rng.integers(0, len(case.makers))
    args = []
    for k, maker in enumerate(case.makers):
        x = np.asarray(maker(rng, (2,)), dtype=float)
        if k == k_bad:
            x1, _ = _sprinkle(x[1], rng, len(bad), bad)
            x1, _ = _sprinkle(x1, rng, extra, SPECIAL)
            x = np.stack([x[0], x1])
        args.append(_cast(x, dtype))
    out = JITTED[name](*args)
    for leaf, core in zip(_leaves(out), case.out, strict=True):
        assert leaf.shape == (2, *core)
        if not case.bool_out:
            good = np.asarray(leaf[0], np.float64)
            assert np.all(np.isfinite(good)), (name, args, good)


# --------------------------------------------------------------------------- pinned cases

_ROTS = np.broadcast_to(np.eye(3), (2, N_MEAN, 3, 3))
_PTS = np.ones((2, N_PAIR, 3))


@pytest.mark.parametrize(
    ("name", "call"),
    [
        ("chordal_mean", lambda: so3.chordal_mean(_ROTS, np.ones((3, N_MEAN)))),
        ("geodesic_mean", lambda: so3.geodesic_mean(_ROTS, np.ones((3, N_MEAN)))),
        ("geodesic_median", lambda: so3.geodesic_median(_ROTS, np.ones((3, N_MEAN)))),
        ("align_vectors", lambda: so3.align_vectors(_PTS, _PTS, np.ones((3, N_PAIR)))),
        ("align_vectors_rmsd", lambda: so3.align_vectors_rmsd(_PTS, _PTS, np.ones((3, N_PAIR)))),
        ("umeyama", lambda: so3.umeyama(_PTS, _PTS, np.ones((3, N_PAIR)))),
    ],
)
def test_weights_whose_batch_axes_do_not_broadcast(name, call):
    """Data of batch (2,) with weights of batch (3,)."""
    with pytest.raises(ValueError, match=rf"^so3jax\.{name}: "):
        call()


@pytest.mark.filterwarnings("ignore::DeprecationWarning")  # jnp's complex-to-real cast
@pytest.mark.parametrize("name", sorted(PREDICATES))
def test_complex_input_to_the_predicates(name):
    R = np.eye(3, dtype=np.complex64) * (1 + 1j)
    with pytest.raises(ValueError, match=rf"^so3jax\.{public_name(name)}: expected R to be real"):
        TABLE[name].fn(R)  # type: ignore[operator]
