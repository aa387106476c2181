r"""Finite rotation groups as rotation matrices.

``rotation_group`` builds the cyclic, dihedral, tetrahedral, octahedral and icosahedral
groups in scipy's orientation (``Rotation.create_group``), from exact closed forms: the
entries of T, O and I are evaluated in exact arithmetic (Q(sqrt 5) for the golden ratio)
and rounded once; those of C_n and D_n are cos and sin of 2 pi k / n after reduction to
the first octant, with the exact values of 0, 30 and 45 degrees.
"""

from __future__ import annotations

import itertools
import math
import re
from fractions import Fraction
from functools import lru_cache
from typing import NamedTuple

import jax.numpy as jnp
import numpy as np
from jax import Array
from jax.typing import DTypeLike

from ._numerics import default_float
from ._typing import Float

# ---------------------------------------------------------------------------
# Exact construction (numpy float64, at trace time)
# ---------------------------------------------------------------------------

# sqrt(5) to 2^-200, so that an exact a + b sqrt(5) rounds correctly to float64.
_SQRT5 = Fraction(math.isqrt(5 << 400), 1 << 200)


class _Q5(NamedTuple):
    """a + b sqrt(5) with rational a, b."""

    a: Fraction
    b: Fraction

    def __add__(self, o):  # type: ignore[override]
        return _Q5(self.a + o.a, self.b + o.b)

    def __sub__(self, o):
        return _Q5(self.a - o.a, self.b - o.b)

    def __mul__(self, o):  # type: ignore[override]
        return _Q5(self.a * o.a + 5 * self.b * o.b, self.a * o.b + self.b * o.a)

    def __neg__(self):
        return _Q5(-self.a, -self.b)

    def __float__(self) -> float:
        return float(self.a + self.b * _SQRT5)


def _q5(a: int | Fraction, b: int | Fraction = 0) -> _Q5:
    return _Q5(Fraction(a), Fraction(b))


def _exact_matrix(u: tuple[_Q5, ...], scale_sq: Fraction) -> list[list[float]]:
    """Rotation matrix of the unit quaternion s u (wxyz) with s^2 = ``scale_sq``.

    The homogeneous quadratic form, so no "1 - 2(...)" rounding; each entry rounded once.
    """
    w, x, y, z = u
    two = _q5(2)
    rows = [
        [w * w + x * x - y * y - z * z, two * (x * y - w * z), two * (x * z + w * y)],
        [two * (x * y + w * z), w * w - x * x + y * y - z * z, two * (y * z - w * x)],
        [two * (x * z - w * y), two * (y * z + w * x), w * w - x * x - y * y + z * z],
    ]
    s = _q5(scale_sq)
    return [[float(s * e) for e in row] for row in rows]


def _tetrahedral_quats() -> list[tuple[tuple[_Q5, ...], Fraction]]:
    """Identity, pi about x, y, z, then the 8 thirds of a turn about the cube diagonals."""
    one, zero = _q5(1), _q5(0)
    units = [tuple(one if i == j else zero for j in range(4)) for i in range(4)]
    out = [(u, Fraction(1)) for u in units]
    for signs in itertools.product((1, -1), repeat=3):
        out.append(((one, *(_q5(s) for s in signs)), Fraction(1, 4)))
    return out


def _octahedral_extra() -> list[tuple[tuple[_Q5, ...], Fraction]]:
    """Quarter turns about the axes and half turns about the edge midpoints: (e_i +- e_j)/sqrt 2."""
    out = []
    for i, j in itertools.combinations(range(4), 2):
        for s in (1, -1):
            u = [_q5(0)] * 4
            u[i], u[j] = _q5(1), _q5(s)
            out.append((tuple(u), Fraction(1, 2)))
    return out


def _is_even(perm: tuple[int, ...]) -> bool:
    inversions = sum(perm[i] > perm[j] for i in range(4) for j in range(i + 1, 4))
    return inversions % 2 == 0


def _icosahedral_extra() -> list[tuple[tuple[_Q5, ...], Fraction]]:
    """The 48 rotations whose quaternions are even permutations of (1/2, 1/(2 phi), phi/2, 0)
    with any signs, the permutations taken in scipy's xyzw storage order."""
    quarter = Fraction(1, 4)
    # 1/2, 1/(2 phi) = (sqrt 5 - 1)/4, phi/2 = (sqrt 5 + 1)/4
    half, b, c = _q5(Fraction(1, 2)), _q5(-quarter, quarter), _q5(quarter, quarter)
    base = (half, b, c, _q5(0))  # x, y, z, w
    seen, out = set(), []
    for perm in itertools.permutations(range(4)):
        if not _is_even(perm):
            continue
        xyzw = [base[k] for k in perm]
        for signs in itertools.product((1, -1), repeat=3):
            it = iter(signs)
            xyzw_s = [e if e == _q5(0) else (e if next(it) > 0 else -e) for e in xyzw]
            u = (xyzw_s[3], *xyzw_s[:3])
            first = next(e for e in u if e != _q5(0))
            if float(first) < 0:  # q and -q: keep one
                u = tuple(-e for e in u)
            if u not in seen:
                seen.add(u)
                out.append((u, Fraction(1)))
    return out


def _cos_sin_turn(k: int, n: int) -> tuple[float, float]:
    """cos and sin of 2 pi k / n, reduced to [0, pi/4] by symmetry so each is rounded once."""
    f = Fraction(k % n, n)
    sin_sign = cos_sign = 1.0
    swap = False
    if f > Fraction(1, 2):
        f, sin_sign = 1 - f, -1.0
    if f > Fraction(1, 4):
        f, cos_sign = Fraction(1, 2) - f, -1.0
    if f > Fraction(1, 8):
        f, swap = Fraction(1, 4) - f, True
    if f == 0:
        c, s = 1.0, 0.0
    elif f == Fraction(1, 8):
        c = s = math.sqrt(0.5)
    elif f == Fraction(1, 12):
        c, s = math.sqrt(3.0) / 2, 0.5
    else:
        c, s = math.cos(2 * math.pi * float(f)), math.sin(2 * math.pi * float(f))
    if swap:
        c, s = s, c
    return cos_sign * c, sin_sign * s


def _planar(axis: int, c: float, s: float, flip: bool) -> np.ndarray:
    """[[c, -s], [s, c]] (or the half turn [[c, s], [s, -c]] if ``flip``) in the plane
    (e_{a+1}, e_{a+2}), and 1 (or -1) along e_a."""
    e1, e2 = (axis + 1) % 3, (axis + 2) % 3
    M = np.zeros((3, 3))
    M[axis, axis] = -1.0 if flip else 1.0
    M[e1, e1], M[e2, e2] = c, (-c if flip else c)
    M[e1, e2], M[e2, e1] = (s if flip else -s), s
    return M


_NAME = re.compile(r"([CD])([0-9]+)")
_FN = "rotation_group"


@lru_cache(maxsize=64)
def _group_table(name: str, axis: int) -> np.ndarray:
    if name in ("T", "O", "I"):
        quats = _tetrahedral_quats()
        if name == "O":
            quats += _octahedral_extra()
        elif name == "I":
            quats += _icosahedral_extra()
        table = np.array([_exact_matrix(u, s) for u, s in quats])
    else:
        kind, n = name[0], int(name[1:])
        turns = [_cos_sin_turn(k, n) for k in range(n)]
        mats = [_planar(axis, c, s, flip=False) for c, s in turns]
        if kind == "D":
            # Half turns about cos(pi k / n) e_{a+1} + sin(pi k / n) e_{a+2}: their
            # matrices hold cos and sin of the double angle 2 pi k / n.
            mats += [_planar(axis, c, s, flip=True) for c, s in turns]
        table = np.stack(mats)
    table.setflags(write=False)
    return table


def rotation_group(
    name: str, axis: str = "z", dtype: DTypeLike | None = None
) -> Float[Array, "k 3 3"]:
    r"""The rotations of a finite rotation group, as scipy's ``Rotation.create_group``.

    "C<n>": the n turns 2 pi j / n about ``axis`` (cyclic, n elements). "D<n>": those
    and the n half turns about cos(pi j / n) e_1 + sin(pi j / n) e_2 (dihedral, 2n
    elements), where (e_1, e_2) follows ``axis`` cyclically (y, z for x; z, x for y;
    x, y for z). "T", "O", "I": the rotations of the tetrahedron (12), cube (24) and
    icosahedron (60) in scipy's orientation: T and O map the coordinate axes onto
    themselves (their matrices are signed permutations), and I contains T. ``axis`` is
    ignored for T, O and I.

    The entries are exact to rounding (closed forms, the golden ratio for I, evaluated
    in float64 and cast once). The identity comes first; the order of the others is
    fixed but not scipy's.

    Args:
        name: "C<n>" or "D<n>" with an integer n >= 1, or "T", "O" or "I" (static).
        axis: the n-fold axis of C<n> and D<n>: "x", "y" or "z" (either case).
        dtype: floating dtype of the result (default: JAX's default float).

    Returns:
        The group's rotation matrices, shape (k, 3, 3).

    Raises:
        ValueError: for an unknown name, n < 1, an axis other than x, y, z, or a
            non-floating dtype.

    Examples:
        >>> so3.rotation_group("O").shape
        (24, 3, 3)
        >>> print(so3.rotation_group("C4", axis="x")[1].round(4))
        [[ 1.  0.  0.]
         [ 0.  0. -1.]
         [ 0.  1.  0.]]
    """
    if not isinstance(name, str):
        raise ValueError(f"so3jax.{_FN}: name must be a string, got {name!r}")
    match = _NAME.fullmatch(name)
    if name not in ("T", "O", "I") and match is None:
        raise ValueError(
            f"so3jax.{_FN}: name must be 'C<n>', 'D<n>' (integer n >= 1), 'T', 'O' or 'I', "
            f"got {name!r}"
        )
    if match is not None and int(match.group(2)) < 1:
        raise ValueError(f"so3jax.{_FN}: name {name!r}: the order n must be >= 1")
    if not isinstance(axis, str) or axis.lower() not in ("x", "y", "z"):
        raise ValueError(f"so3jax.{_FN}: axis must be 'x', 'y' or 'z', got {axis!r}")
    dtype = jnp.dtype(dtype) if dtype is not None else default_float()
    if not jnp.issubdtype(dtype, jnp.floating):
        raise ValueError(f"so3jax.{_FN}: dtype must be a floating dtype, got {dtype}")
    if match is not None:
        name = f"{match.group(1)}{int(match.group(2))}"  # "C04" is C4
    return jnp.asarray(_group_table(name, "xyz".index(axis.lower())), dtype=dtype)
