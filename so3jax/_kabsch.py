r"""The alignment kernel, and the sample-axis checks shared with the means.

Kabsch/Wahba and Umeyama (``_align``) rest on one kernel: the rotation maximising
tr(R^T H) for a 3x3 correlation matrix H = sum_i w_i a_i b_i^T, which is the nearest
rotation to H, with a documented answer where H does not fix the rotation (rank 1 or 0).
It comes from an SVD of H, not from Horn's closed form (``_polar``): that one finds the
top root of a quartic whose coefficients lose the rotation about the dominant axis when
s_2 << s_1 (0.3 rad off in float32 on a noise-free 100:1:1 point cloud, 0.5 rad in
float64 at s_1 / s_2 = 5e12), while the SVD keeps it to the rounding of the data.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from jax import Array
from jax.typing import ArrayLike

from ._numerics import eps
from ._quat_raw import to_matrix_raw
from ._skew import cross, det3, hat_raw
from ._so3 import matvec_raw, transpose

# ---------------------------------------------------------------------------
# Shared checks for reductions over a sample axis
# ---------------------------------------------------------------------------


def check_samples(fn: str, name: str, x: Array, core: tuple[int, ...]) -> None:
    """Raise ``ValueError`` unless ``x`` has a sample axis in front of its core axes."""
    if x.ndim < len(core) + 1:
        inner = ", ".join(["n", *(str(k) for k in core)])
        raise ValueError(
            f"so3jax.{fn}: expected {name} of shape (..., {inner}), got shape {tuple(x.shape)}"
        )


def prepare_weights(fn: str, weights: ArrayLike | None, n: int, work_dtype) -> Array:
    """Weights of shape (..., n) cast to the data's compute dtype; ones when None.

    The data alone fix the output dtype (integer or float64 weights must not turn a
    float32 problem into a float64 one).
    """
    if weights is None:
        return jnp.ones((n,), dtype=work_dtype)
    w = jnp.asarray(weights)
    if w.ndim < 1 or w.shape[-1] != n:
        raise ValueError(
            f"so3jax.{fn}: expected weights of shape (..., n) with n = {n}, "
            f"got shape {tuple(w.shape)}"
        )
    return w.astype(work_dtype)


# ---------------------------------------------------------------------------
# Raw kernels
# ---------------------------------------------------------------------------


def _unit(v: Array) -> tuple[Array, Array]:
    """v / |v| and whether |v| > 0; the zero vector maps to 0 with a finite gradient."""
    sq = jnp.sum(v * v, axis=-1, keepdims=True)
    positive = sq > 0
    return v * jax.lax.rsqrt(jnp.where(positive, sq, 1.0)), positive[..., 0]


def minimal_rotation_raw(x: Array, y: Array) -> Array:
    r"""The smallest rotation taking unit x to unit y.

    Its quaternion is (|x + y|^2 / 2, x times (x + y)) up to scale (the half-way
    rotation; |x + y|^2 / 2 = 1 + x.y and x times (x + y) = x times y, both without
    cancellation, so the axis stays orthogonal to x up to y = -x). For y = -x (q = 0) any half-turn
    about an axis perpendicular to x is minimal; the axis x times e_k, with e_k the
    coordinate axis least aligned with x, is taken (as scipy does).
    """
    h = x + y
    w = 0.5 * jnp.sum(h * h, axis=-1, keepdims=True)
    q = jnp.concatenate([w, cross(x, h)], axis=-1)
    k = jnp.argmin(jnp.abs(x), axis=-1)
    e = jax.nn.one_hot(k, 3, dtype=x.dtype)
    perp, _ = _unit(cross(x, e))
    q_half_turn = jnp.concatenate([jnp.zeros_like(w), perp], axis=-1)
    # |q|^2 >= eps^4 stays a normal number, so the 2 / |q|^2 of to_matrix_raw is exact.
    antiparallel = jnp.sum(q * q, axis=-1, keepdims=True) < eps(x) ** 4
    return to_matrix_raw(jnp.where(antiparallel, q_half_turn, q))


@jax.custom_jvp
def _svd_rotation(H: Array, U: Array, Vt: Array) -> tuple[Array, Array]:
    """R = U diag(1, 1, d) V^T and s = (s_1, s_2, d s_3), d = det(U V^T), from H = U S V^T."""
    d = jnp.where(det3(U) * det3(Vt) < 0, -1.0, 1.0)
    signs = jnp.stack([jnp.ones_like(d), jnp.ones_like(d), d], axis=-1)
    U = U * signs[..., None, :]
    R = U @ Vt
    s = jnp.einsum("...ji,...jk,...ik->...i", U, H, Vt)  # u_i^T H v_i
    return R, s


@_svd_rotation.defjvp
def _svd_rotation_jvp(primals, tangents):
    # The derivative of the polar factor (as in _polar): dR = R [w]x with
    # (tr(S) I - S) w = vee(R^T dH - dH^T R), S = R^T H = V diag(s) V^T, solved in the
    # V frame where tr(S) I - S = diag(s_2 + s_3, s_1 + s_3, s_1 + s_2). Finite for
    # repeated singular values; singular only where the minimiser is not unique.
    H, U, Vt = primals
    dH = tangents[0]
    R, s = _svd_rotation(H, U, Vt)
    V = transpose(Vt)
    Uc = R @ V
    ds = jnp.einsum("...ji,...jk,...ik->...i", Uc, dH, Vt)
    X = transpose(R) @ dH
    B = X - transpose(X)
    rhs = jnp.stack([B[..., 2, 1], B[..., 0, 2], B[..., 1, 0]], axis=-1)
    pair_sums = jnp.stack([s[..., 1] + s[..., 2], s[..., 0] + s[..., 2], s[..., 0] + s[..., 1]], -1)
    w = matvec_raw(V, matvec_raw(Vt, rhs) / pair_sums)
    return (R, s), (R @ hat_raw(w), ds)


def _slack(n: int, x: Array) -> float:
    """(8 + sqrt(n)) eps: a few roundings per product, the sum's error growing like sqrt(n)."""
    return (8.0 + n**0.5) * eps(x)


def rounding_floor(w: Array, a: Array, b: Array) -> Array:
    """G = (8 + sqrt(n)) eps sum_i |w_i| |a_i| |b_i|^T (entrywise |.|), bounding |fl(H) - H|."""
    a, b, w = jax.lax.stop_gradient((a, b, w))
    G = jnp.einsum("...n,...ni,...nj->...ij", jnp.abs(w), jnp.abs(a), jnp.abs(b))
    return _slack(a.shape[-2], a) * G


def kabsch_raw(H: Array, G: Array) -> tuple[Array, Array, Array]:
    r"""argmax over rotations of tr(R^T H) for H (..., 3, 3), with H's signed singular values.

    The rank is decided against the rounding floor G (``rounding_floor``): the rounding
    of the data and of the sum H = sum_i w_i a_i b_i^T moves entry (j, k) of H by at most
    about G_jk, so H's error in the plane of the two smaller singular directions is at
    most tol_2 = || |U_2|^T G |V_2| || (U_2, V_2 their singular vectors, entrywise |.|),
    and its norm by at most tol_1 = |G|. An error in the dominant entries of H (large
    weights, long vectors) thus does not hide a well-measured second direction.

    Rank >= 2 (s_2 > tol_2): R = U diag(1, 1, det(U V^T)) V^T from H = U S V^T, with the
    polar factor's derivative (finite for repeated singular values). Rank 1 (s_2 <= tol_2,
    s_1 > tol_1: all a_i on one line, all b_i on one line, to rounding): only v_1 -> u_1
    is fixed; the smallest such rotation is returned. Rank 0 (s_1 <= tol_1: no data): I.
    Non-finite H: NaN (the SVD never sees it; LAPACK's can hang on Inf/NaN).

    Returns:
        (R, s, generic): s = (s_1, s_2, det(U V^T) s_3), and whether the rank is >= 2.
    """
    finite = jnp.all(jnp.isfinite(H), axis=(-2, -1))
    eye = jnp.broadcast_to(jnp.eye(3, dtype=H.dtype), H.shape)
    H = jnp.where(finite[..., None, None], H, eye)
    # R is blind to a positive scale: H / max |H_jk| keeps the SVD and the unit vectors
    # below clear of overflow.
    m = jax.lax.stop_gradient(jnp.max(jnp.abs(H), axis=(-2, -1)))
    m = jnp.where(m > 0, m, 1.0)[..., None, None]
    H, G = H / m, jnp.where(finite[..., None, None], G, 0.0) / m
    # The SVD decides the case and gives the directions; its own derivative is NaN for
    # repeated singular values, so none flows through it.
    U, s, Vt = jnp.linalg.svd(jax.lax.stop_gradient(H))
    tol_2 = jnp.sqrt(
        jnp.sum((jnp.abs(U[..., :, 1:]).mT @ G @ jnp.abs(Vt[..., 1:, :]).mT) ** 2, axis=(-2, -1))
    )
    zero = s[..., 0] <= jnp.sqrt(jnp.sum(G * G, axis=(-2, -1)))
    rank1 = ~zero & (s[..., 1] <= tol_2)
    generic = ~(zero | rank1)
    g = generic[..., None, None]
    R_generic, s = _svd_rotation(jnp.where(g, H, eye), jnp.where(g, U, eye), jnp.where(g, Vt, eye))
    # Rank 1: H = s_1 u_1 v_1^T. H v_1 and H^T u_1 (fixed v_1, u_1) carry the right
    # first-order change of u_1 and v_1.
    a_dir, _ = _unit(matvec_raw(H, Vt[..., 0, :]))
    b_dir, _ = _unit(matvec_raw(transpose(H), U[..., :, 0]))
    e_x = jnp.zeros_like(a_dir).at[..., 0].set(1.0)
    use_dirs = rank1[..., None]
    R_line = minimal_rotation_raw(jnp.where(use_dirs, b_dir, e_x), jnp.where(use_dirs, a_dir, e_x))
    R = jnp.where(rank1[..., None, None], R_line, eye)
    R = jnp.where(g, R_generic, R)
    R = jnp.where(finite[..., None, None], R, jnp.nan)
    return R, jnp.where(finite[..., None], s * m[..., 0], jnp.nan), generic


def primary_raw(a: Array, b: Array, w: Array, primary: Array) -> Array:
    """Align pair ``primary`` (a one-hot mask) exactly, the rest (weights w) best about it.

    R = R_phi R_0: R_0 the smallest rotation taking b_p to a_p (unit), then the angle
    phi about p = a_p maximising sum_i w_i a_i . R_phi c_i, c_i = R_0 b_i: the direction
    of (sum_i w_i c_i'.a_i', sum_i w_i p.(c_i' x a_i')) with c_i' = p x c_i, a_i' = p x a_i
    (scipy's align-constrain step, without its cancellation). Rounding moves these
    sums by about eps sum_i w_i (|c_i| |a_i'| + |c_i'| |a_i|) (times 8 + sqrt(n), as
    ``rounding_floor``); below that (no pair off the axis) phi = 0 and R = R_0. A zero
    primary vector gives NaN.
    """
    k = jnp.argmax(primary, axis=-1)[..., None, None]
    a_p, a_ok = _unit(jnp.take_along_axis(a, k, axis=-2)[..., 0, :])
    b_p, b_ok = _unit(jnp.take_along_axis(b, k, axis=-2)[..., 0, :])
    R0 = minimal_rotation_raw(b_p, a_p)
    c = jnp.einsum("...ij,...nj->...ni", R0, b)
    # Through the components off the axis, p x c_i and p x a_i: no cancellation.
    axis = a_p[..., None, :]
    c_off, a_off = cross(axis, c), cross(axis, a)
    cos_sum = jnp.sum(w * jnp.sum(c_off * a_off, axis=-1), axis=-1)
    sin_sum = jnp.sum(w * jnp.sum(cross(c_off, a_off) * axis, axis=-1), axis=-1)
    norm = jax.lax.stop_gradient(
        jnp.sqrt(jnp.sum(c * c, axis=-1) * jnp.sum(a_off * a_off, axis=-1))
        + jnp.sqrt(jnp.sum(c_off * c_off, axis=-1) * jnp.sum(a * a, axis=-1))
    )
    tol = _slack(a.shape[-2], a) * jnp.sum(jnp.abs(w) * norm, axis=-1)
    # Scaled by the larger part first: their squares can overflow in float32.
    big = jnp.maximum(jnp.abs(cos_sum), jnp.abs(sin_sum))
    none = big <= tol  # no pair off the axis; NaN stays NaN
    x = cos_sum / jnp.where(none, 1.0, big)
    y = sin_sum / jnp.where(none, 1.0, big)
    inv = jax.lax.rsqrt(jnp.where(none, 1.0, x * x + y * y))
    cos_phi = jnp.where(none, 1.0, x * inv)[..., None, None]
    sin_phi = jnp.where(none, 0.0, y * inv)[..., None, None]
    K = hat_raw(a_p)
    R_phi = (
        jnp.broadcast_to(jnp.eye(3, dtype=a.dtype), K.shape)
        + sin_phi * K
        + (1.0 - cos_phi) * (K @ K)
    )
    ok = (a_ok & b_ok)[..., None, None]
    return jnp.where(ok, R_phi @ R0, jnp.nan)
