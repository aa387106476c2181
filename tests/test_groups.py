"""Finite rotation groups and reduction, against scipy's create_group / reduce and mpmath."""

from __future__ import annotations

import itertools

import jax
import jax.numpy as jnp
import mpmath
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from so3jax._groups import rotation_group
from so3jax._reduce import reduce

from helpers import as_jnp, assert_finite, check_transforms, random_rotations

CYCLIC = [*(f"C{n}" for n in (*range(1, 13), 17, 24, 60))]
DIHEDRAL = [*(f"D{n}" for n in (*range(1, 13), 17, 24, 60))]
NAMES = [*CYCLIC, *DIHEDRAL, "T", "O", "I"]
ORDER = {"T": 12, "O": 24, "I": 60}


def order(name: str) -> int:
    if name in ORDER:
        return ORDER[name]
    return int(name[1:]) * (2 if name[0] == "D" else 1)


def scipy_group(name: str, axis: str = "z") -> np.ndarray:
    return Rotation.create_group(name, axis.upper()).as_matrix()


def match(A: np.ndarray, B: np.ndarray) -> np.ndarray:
    """For each matrix of A, the largest entry difference to the nearest matrix of B."""
    return np.abs(A[:, None] - B[None]).max(axis=(-1, -2)).min(axis=1)


# ---------------------------------------------------------------------------
# rotation_group
# ---------------------------------------------------------------------------


def test_groups_equal_scipy_as_sets():
    for name, axis in itertools.product(NAMES, "xyzXYZ"):
        G = np.asarray(rotation_group(name, axis), np.float64)
        S = scipy_group(name, axis)
        assert G.shape == (order(name), 3, 3) == S.shape, name
        np.testing.assert_array_equal(G[0], np.eye(3))
        assert match(G, S).max() <= 1e-14, (name, axis)
        assert match(S, G).max() <= 1e-14, (name, axis)


def test_groups_are_closed_and_distinct():
    for name, axis in [
        *itertools.product(CYCLIC + DIHEDRAL, "xyz"),
        ("T", "z"),
        ("O", "z"),
        ("I", "z"),
    ]:
        G = np.asarray(rotation_group(name, axis), np.float64)
        k = G.shape[0]
        eye = np.broadcast_to(np.eye(3), G.shape)
        np.testing.assert_allclose(G @ np.swapaxes(G, -1, -2), eye, atol=1e-15)
        np.testing.assert_allclose(np.linalg.det(G), 1.0, atol=1e-15)
        products = np.einsum("aij,bjk->abik", G, G).reshape(-1, 3, 3)
        assert match(products, G).max() <= 1e-14, name  # closed under composition
        gaps = np.abs(G[:, None] - G[None]).max(axis=(-1, -2)) + 10 * np.eye(k)
        assert gaps.min() > 1e-3, name  # k distinct elements


def test_groups_are_exact_to_rounding():
    mpmath.mp.dps = 40
    phi = (1 + mpmath.sqrt(5)) / 2
    exact = [mpmath.mpf(0), mpmath.mpf(1) / 2, mpmath.mpf(1), phi / 2, 1 / (2 * phi)]
    allowed = {float(s * x) for x in exact for s in (1, -1)}  # correctly rounded
    for name in ["T", "O", "I"]:
        entries = set(np.asarray(rotation_group(name), np.float64).ravel().tolist())
        assert entries <= allowed, (name, entries - allowed)
    # C_n and D_n: Rodrigues' formula in mpmath; every entry within 1 ulp.
    worst = 0.0
    for name, axis in itertools.product(["C5", "C7", "C12", "C24", "D9", "D12", "D60"], "xyz"):
        n, a = int(name[1:]), "xyz".index(axis)
        e1, e2 = np.eye(3)[(a + 1) % 3], np.eye(3)[(a + 2) % 3]
        ref = []
        for k in range(n):
            t = 2 * mpmath.pi * k / n
            K = mpmath.matrix(3, 3)
            K[(a + 2) % 3, (a + 1) % 3], K[(a + 1) % 3, (a + 2) % 3] = 1, -1
            ref.append(mpmath.eye(3) + mpmath.sin(t) * K + (1 - mpmath.cos(t)) * K * K)
        if name[0] == "D":
            for k in range(n):
                t = mpmath.pi * k / n
                u = mpmath.matrix((mpmath.cos(t) * e1 + mpmath.sin(t) * e2).tolist())
                ref.append(2 * u * u.T - mpmath.eye(3))
        ref64 = np.array([[[float(M[i, j]) for j in range(3)] for i in range(3)] for M in ref])
        G = np.asarray(rotation_group(name, axis), np.float64)
        err = np.abs(G - ref64) / (np.spacing(np.abs(ref64)) + 1e-30)
        worst = max(worst, float(err.max()))
    assert worst <= 1.0, worst


def test_group_dtype(dtype):
    G = rotation_group("I", dtype=dtype)
    assert G.dtype == dtype
    np.testing.assert_allclose(np.asarray(G, np.float64)[0], np.eye(3))
    assert match(np.asarray(G, np.float64), scipy_group("I")).max() <= 1e-7
    assert rotation_group("D3").dtype == jnp.float64  # default float (x64 on)
    assert rotation_group("O", dtype=jnp.bfloat16).dtype == jnp.bfloat16
    # "C04" is C4; the axis of T, O, I is checked but ignored
    np.testing.assert_array_equal(rotation_group("C04", "X"), rotation_group("C4", "x"))
    np.testing.assert_array_equal(rotation_group("T", "x"), rotation_group("T", "y"))


@pytest.mark.parametrize(
    ("kwargs", "what"),
    [
        ({"name": "C0"}, "name"),
        ({"name": "D0"}, "name"),
        ({"name": "C"}, "name"),
        ({"name": "C-3"}, "name"),
        ({"name": "C2.5"}, "name"),
        ({"name": "c4"}, "name"),
        ({"name": "Y"}, "name"),
        ({"name": "TO"}, "name"),
        ({"name": 4}, "name"),
        ({"name": "C3", "axis": "w"}, "axis"),
        ({"name": "T", "axis": 2}, "axis"),
        ({"name": "D2", "axis": "xy"}, "axis"),
        ({"name": "O", "dtype": jnp.int32}, "dtype"),
    ],
)
def test_group_errors(kwargs, what):
    with pytest.raises(ValueError, match=rf"so3jax\.rotation_group: .*{what}"):
        rotation_group(**kwargs)


# ---------------------------------------------------------------------------
# reduce
# ---------------------------------------------------------------------------


def first_optimal(P, L, Rr, same, window):
    """The oracle: the first pair (row-major) whose L_i P R_j has the smallest angle.

    Pairs whose products R_j L_i are the same matrix (to the tables' rounding) are one
    candidate, entered at its first pair; angles come from scipy, of the float64 matrices
    (the angle of L P R is that of P (R L)). ``clear``: every other candidate's angle is
    larger by more than ``window`` (or equal to within ``same``: an exact tie, taken in
    order). Returns the indices, ``clear``, and whether the optimum is one pair alone.
    """
    L = np.eye(3)[None] if L is None else L
    Rr = np.eye(3)[None] if Rr is None else Rr
    M = np.einsum("jab,ibc->ijac", Rr, L).reshape(-1, 3, 3)
    firsts, size, remaining = [], [], np.arange(M.shape[0])
    while remaining.size:
        equal = np.abs(M[remaining] - M[remaining[0]]).max(axis=(-1, -2)) <= 1e-5
        firsts.append(remaining[0])
        size.append(int(equal.sum()))
        remaining = remaining[~equal]
    firsts, size = np.array(firsts), np.array(size)
    angles = Rotation.from_matrix(np.einsum("nab,kbc->nkac", P, M[firsts]).reshape(-1, 3, 3))
    angle = angles.magnitude().reshape(P.shape[0], firsts.size)
    best = angle.min(axis=1, keepdims=True)
    tied = angle <= best + same
    clear = ~np.any((angle > best + same) & (angle <= best + window), axis=1)
    chosen = np.argmax(tied, axis=1)  # candidates are in the order of their first pairs
    index = firsts[chosen]
    alone = (tied.sum(axis=1) == 1) & (size[chosen] == 1)
    k_r = Rr.shape[0]
    return index // k_r, index % k_r, clear, alone


CASES = [
    ("C6", None, "x"),
    ("D5", None, "y"),
    ("T", None, "z"),
    ("O", None, "z"),
    ("I", None, "z"),
    (None, "D3", "x"),
    (None, "I", "z"),
    ("T", "C5", "z"),  # trivial intersection: the optimal pair is unique
    ("I", "C7", "y"),
    ("O", "O", "z"),  # every product repeats: ties everywhere
    ("I", "I", "z"),
    ("D4", "C6", "x"),
    ("D60", "D60", "z"),  # small reduced angles, where |w| alone cannot choose
]


@pytest.mark.parametrize(("left", "right", "axis"), CASES, ids=[f"{a}-{b}" for a, b, _ in CASES])
def test_reduce_against_scipy(left, right, axis, dtype, tol):
    P = random_rotations(300, seed=5)
    L = None if left is None else rotation_group(left, axis, dtype=dtype)
    Rr = None if right is None else rotation_group(right, axis, dtype=dtype)
    Q, i, j = jax.jit(lambda R: reduce(R, L, Rr, return_indices=True))(as_jnp(P, dtype))
    assert Q.dtype == dtype and Q.shape == P.shape
    Q = np.asarray(Q, np.float64)

    # scipy reduces by the same tables (their equality to create_group is tested above),
    # so that its indices index them.
    L64 = None if L is None else np.asarray(L, np.float64)
    R64 = None if Rr is None else np.asarray(Rr, np.float64)
    sp_l = None if L64 is None else Rotation.from_matrix(L64)
    sp_r = None if R64 is None else Rotation.from_matrix(R64)
    ref, sp_i, sp_j = Rotation.from_matrix(P).reduce(sp_l, sp_r, return_indices=True)
    same, window = (1e-12, 1e-9) if dtype == np.float64 else (1e-6, 1e-4)
    e_i, e_j, clear, alone = first_optimal(P, L64, R64, same, window)
    assert clear.mean() > 0.95

    # The angle is scipy's; Q is the product of the chosen elements.
    angle = Rotation.from_matrix(Q).magnitude()
    np.testing.assert_allclose(angle[clear], ref.magnitude()[clear], atol=10 * tol, rtol=0)
    assert np.all(angle <= ref.magnitude() + 1e-5)
    chosen = P
    if L64 is not None:
        assert i is not None and i.shape == (300,)
        chosen = L64[np.asarray(i)] @ chosen
    else:
        assert i is None
    if R64 is not None:
        assert j is not None and j.shape == (300,)
        chosen = chosen @ R64[np.asarray(j)]
    else:
        assert j is None
    np.testing.assert_allclose(Q, chosen, atol=10 * tol, rtol=0)

    # Indices: the first optimal pair; where it is unique, scipy's pair and rotation.
    if left is not None:
        np.testing.assert_array_equal(np.asarray(i)[clear], e_i[clear])
    if right is not None:
        np.testing.assert_array_equal(np.asarray(j)[clear], e_j[clear])
    unique = clear & alone
    if left is None or right is None or left in ("T", "I") and right[0] == "C":
        assert unique.mean() > 0.95
    np.testing.assert_allclose(Q[unique], ref.as_matrix()[unique], atol=10 * tol, rtol=0)
    if left is not None:
        np.testing.assert_array_equal(np.asarray(i)[unique], sp_i[unique])
    if right is not None:
        np.testing.assert_array_equal(np.asarray(j)[unique], sp_j[unique])


def test_reduce_ties_take_the_first_pair():
    C4, O = rotation_group("C4"), rotation_group("O")
    # Rz(pi/4): Rz(pi/4) and Rz(-pi/4) tie exactly; the identity (index 0) comes first.
    # The identity against O x O: 24 optimal pairs (l, l^-1); (0, 0) comes first.
    Rz = Rotation.from_rotvec([0, 0, np.pi / 4]).as_matrix()
    Q1, i1, Q2, i2, j2 = jax.jit(
        lambda R: (*reduce(R, left=C4, return_indices=True)[:2], *reduce(jnp.eye(3), O, O, True))
    )(Rz)
    assert int(i1) == 0 and (int(i2), int(j2)) == (0, 0)
    np.testing.assert_allclose(Q1, Rz, atol=1e-15)
    np.testing.assert_allclose(Q2, np.eye(3), atol=1e-15)


def test_traced_sets_agree_with_concrete(dtype):
    """Sets passed as traced arguments (no merging of repeated products) choose the same."""
    P = as_jnp(random_rotations(200, seed=7), dtype)
    for left, right in [("I", "I")]:
        L, Rr = rotation_group(left, dtype=dtype), rotation_group(right, dtype=dtype)
        concrete = jax.jit(lambda P, L=L, Rr=Rr: reduce(P, L, Rr, return_indices=True))(P)
        traced = jax.jit(lambda P, L, Rr: reduce(P, L, Rr, return_indices=True))(P, L, Rr)
        for a, b in zip(concrete, traced, strict=True):
            if a is not None:
                np.testing.assert_array_equal(np.asarray(a), np.asarray(b))


def test_reduce_transforms():
    P = random_rotations(12, seed=8).reshape(4, 3, 3, 3)
    L, Rr = rotation_group("O"), rotation_group("D3", "x")
    check_transforms(lambda R: reduce(R, L, Rr, return_indices=True), P, atol=1e-15)
    # vmap over a set: each slice is reduced by its own (traced) group
    rot = Rotation.from_rotvec([0.3, -0.2, 0.5]).as_matrix()
    Ls = jnp.stack([L, rot @ L @ rot.T])
    out = jax.jit(jax.vmap(lambda Lk: reduce(P[0], Lk)))(Ls)
    each = jax.jit(lambda: [reduce(P[0], Ls[k]) for k in range(2)])()
    np.testing.assert_allclose(out, np.stack(each), atol=1e-15)


def test_reduce_gradient():
    """Piecewise constant choice: the derivative is that of L_i R R_j (central differences)."""
    P = random_rotations(5, seed=9)
    L, Rr = rotation_group("T"), rotation_group("C3", "x")
    C = np.random.default_rng(0).normal(size=(5, 3, 3))

    @jax.jit
    def f(R, Lset):
        return jnp.sum(reduce(R, Lset, Rr) * C)

    g_R, g_L = jax.jit(jax.grad(f, argnums=(0, 1)))(jnp.asarray(P), L)
    assert_finite((g_R, g_L), "reduce gradient")
    E = np.random.default_rng(1).normal(size=P.shape)
    h = 1e-6
    fd = (f(P + h * E, L) - f(P - h * E, L)) / (2 * h)
    np.testing.assert_allclose(np.sum(np.asarray(g_R) * E), fd, rtol=1e-7)
    EL = np.random.default_rng(2).normal(size=L.shape)
    fd_L = (f(P, L + h * EL) - f(P, L - h * EL)) / (2 * h)
    np.testing.assert_allclose(np.sum(np.asarray(g_L) * EL), fd_L, rtol=1e-7)


def test_reduce_nan_and_identity_sets():
    P = random_rotations(3, seed=10)
    P[1] = np.nan
    P[2, 0, 0] = np.nan
    fn = jax.jit(reduce, static_argnums=3)
    for sets in [(rotation_group("O"), None), (None, rotation_group("I"))]:
        traced = tuple(None if s is None else jnp.asarray(s) for s in sets)
        for Lset, Rset in [sets, traced]:
            Q, i, j = fn(jnp.asarray(P), Lset, Rset, True)  # concrete, then traced sets
            assert np.all(np.isnan(Q[1])) and np.any(np.isnan(Q[2]))
            assert np.all(np.isfinite(Q[0]))
            k = i if i is not None else j
            assert 0 <= int(k[1]) < 60
    # no sets: R unchanged
    np.testing.assert_array_equal(reduce(P[0]), P[0])
    Q, i, j = reduce(P[0], return_indices=True)
    np.testing.assert_array_equal(Q, P[0])
    assert i is None and j is None


def test_reduce_dtypes_and_batches():
    P = random_rotations(6, seed=11).reshape(3, 1, 2, 3, 3)
    O64 = rotation_group("O")  # float64 sets are cast to R's dtype
    red = jax.jit(reduce, static_argnums=3)
    Q, i, j = red(jnp.asarray(P, jnp.float32), O64, O64, True)
    assert Q.dtype == jnp.float32 and Q.shape == (3, 1, 2, 3, 3) and i.shape == (3, 1, 2)
    assert red(jnp.eye(3, dtype=jnp.int32), O64).dtype == jnp.float64
    assert red(jnp.asarray(P[0, 0, 0], jnp.bfloat16), O64).dtype == jnp.bfloat16
    Q, i, _ = red(P[0, 0, 0], O64, None, True)
    assert Q.shape == (3, 3) and i.shape == ()


@pytest.mark.parametrize(
    ("args", "arg", "expected", "got"),
    [
        ((np.zeros((3, 4)),), "R", r"\(\.\.\., 3, 3\)", r"\(3, 4\)"),
        ((np.zeros((2, 3)), np.zeros((1, 3, 3))), "R", r"\(\.\.\., 3, 3\)", r"\(2, 3\)"),
        ((np.eye(3), np.eye(3)), "left", r"\(k, 3, 3\)", r"\(3, 3\)"),
        ((np.eye(3), np.zeros((2, 2, 3, 3))), "left", r"\(k, 3, 3\)", r"\(2, 2, 3, 3\)"),
        ((np.eye(3), np.zeros((0, 3, 3))), "left", r"\(k, 3, 3\)", r"\(0, 3, 3\)"),
        ((np.eye(3), None, np.zeros((5, 3, 4))), "right", r"\(\.\.\., 3, 3\)", r"\(5, 3, 4\)"),
    ],
)
def test_reduce_shape_errors(args, arg, expected, got):
    message = rf"so3jax\.reduce: expected {arg} of shape {expected}.*got shape {got}"
    with pytest.raises(ValueError, match=message):
        reduce(*args)
