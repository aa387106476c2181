r"""Point-set alignment: Kabsch/Wahba rotations and Umeyama similarities.

Both rest on one kernel (``_kabsch``): the rotation maximising tr(R^T H) for the
correlation matrix H = sum_i w_i a_i b_i^T, from an SVD of H, with a documented answer
where H does not fix the rotation (rank 1 or 0).
"""

from __future__ import annotations

from typing import Literal, overload

import jax.numpy as jnp
import numpy as np
from jax import Array
from jax.typing import ArrayLike

from ._kabsch import check_samples, kabsch_raw, prepare_weights, primary_raw, rounding_floor
from ._numerics import broadcast_batch, check_batch, prepare, safe_divide, safe_sqrt
from ._so3 import matvec_raw, transpose
from ._typing import Float, Real


def _weighted_sum(w: Array, x: Array) -> Array:
    """sum_i w_i x_i over the sample axis -2 of x (..., n, k)."""
    return jnp.einsum("...n,...nk->...k", w, x)


def _prepare_pairs(fn: str, a: ArrayLike, b: ArrayLike, weights: ArrayLike | None):
    shape_a: tuple[int, ...] = tuple(np.shape(a))
    shape_b: tuple[int, ...] = tuple(np.shape(b))
    paired = len(shape_a) >= 2 and len(shape_b) >= 2 and shape_a[-1] == shape_b[-1] == 3
    if paired and shape_a[-2:-1] != shape_b[-2:-1]:  # pairs: sample axes match, never broadcast
        raise ValueError(
            f"so3jax.{fn}: expected a and b of shapes (..., n, 3) with the same n, "
            f"got shapes {shape_a} and {shape_b}"
        )
    (a, b), dtype = prepare(fn, ("a", a, (3,)), ("b", b, (3,)))
    check_samples(fn, "a", a, (3,))
    check_samples(fn, "b", b, (3,))
    w = prepare_weights(fn, weights, a.shape[-2], a.dtype)
    check_batch(fn, [("a", a, 2), ("b", b, 2), ("weights", w, 1)])
    a, b, w = broadcast_batch((a, 2), (b, 2), (w, 1))
    # Negative weights have no least-squares meaning (scipy raises): NaN, as NaN weights.
    return a, b, jnp.where(w < 0, jnp.nan, w), dtype


def align_vectors_raw(a: Array, b: Array, w: Array, weighted: bool = True):
    """Rotation on prepared, broadcast arrays, and what rmsd and sensitivity need.

    ``weighted=False`` (all weights one) skips the primary-pair branch for n > 1.
    Returns (R, H, s, generic, w_fit, primary_count).
    """
    n = a.shape[-2]
    # One pair is aligned exactly as a primary pair (scipy does the same).
    primary = jnp.isposinf(w) if n > 1 else jnp.ones(w.shape, dtype=bool)
    w_fit = jnp.where(jnp.isposinf(w), 0.0, w)  # finite: no NaN from the unused branch
    H = jnp.einsum("...n,...ni,...nj->...ij", w_fit, a, b)
    R, s, generic = kabsch_raw(H, rounding_floor(w_fit, a, b))
    count = jnp.sum(primary, axis=-1)
    if weighted or n == 1:
        R_primary = primary_raw(a, b, jnp.where(primary, 0.0, w_fit), primary)
        R = jnp.where((count > 0)[..., None, None], R_primary, R)
        invalid = (count > 1) | jnp.any(jnp.isnan(w), axis=-1)
        R = jnp.where(invalid[..., None, None], jnp.nan, R)
    return R, H, s, generic, w_fit, count


def _rmsd(a: Array, b: Array, R: Array, w_fit: Array) -> Array:
    residual = a - jnp.einsum("...ij,...nj->...ni", R, b)
    sq = jnp.einsum("...n,...ni,...ni->...", w_fit, residual, residual)
    return safe_sqrt(safe_divide(sq, jnp.sum(w_fit, axis=-1), 0.0))


def _sensitivity(H: Array, s: Array, generic: Array, w: Array, count: Array) -> Array:
    """scipy's mean(w) (kappa I + H H^T) / zeta from the signed singular values s."""
    s1, s2, s3 = s[..., 0], s[..., 1], s[..., 2]
    zeta = (s1 + s2) * (s2 + s3) * (s3 + s1)
    kappa = s1 * s2 + s2 * s3 + s3 * s1
    defined = generic & (zeta > 0)
    scale = jnp.mean(w, axis=-1) / jnp.where(defined, zeta, 1.0)
    eye = jnp.broadcast_to(jnp.eye(3, dtype=H.dtype), H.shape)
    sens = scale[..., None, None] * (kappa[..., None, None] * eye + H @ transpose(H))
    sens = jnp.where(defined[..., None, None], sens, jnp.inf)
    undefined = jnp.isnan(zeta) | (count > 0)
    return jnp.where(undefined[..., None, None], jnp.nan, sens)


# ---------------------------------------------------------------------------
# Public API
# ---------------------------------------------------------------------------


@overload
def align_vectors(
    a: Real[ArrayLike, "*#batch n 3"],
    b: Real[ArrayLike, "*#batch n 3"],
    weights: Real[ArrayLike, "*#batch n"] | None = None,
    *,
    return_sensitivity: Literal[False] = False,
) -> Float[Array, "*#batch 3 3"]: ...


@overload
def align_vectors(
    a: Real[ArrayLike, "*#batch n 3"],
    b: Real[ArrayLike, "*#batch n 3"],
    weights: Real[ArrayLike, "*#batch n"] | None = None,
    *,
    return_sensitivity: Literal[True],
) -> tuple[Float[Array, "*#batch 3 3"], Float[Array, "*#batch 3 3"]]: ...


def align_vectors(
    a: Real[ArrayLike, "*#batch n 3"],
    b: Real[ArrayLike, "*#batch n 3"],
    weights: Real[ArrayLike, "*#batch n"] | None = None,
    *,
    return_sensitivity: bool = False,
) -> Float[Array, "*#batch 3 3"] | tuple[Float[Array, "*#batch 3 3"], Float[Array, "*#batch 3 3"]]:
    r"""The rotation best aligning b to a (Kabsch; Wahba's problem).

    R = argmin over SO(3) of sum_i w_i |a_i - R b_i|^2 = argmax tr(R^T H) with
    H = sum_i w_i a_i b_i^T = U S V^T, so R = U diag(1, 1, det(U V^T)) V^T: the
    determinant fix turns a reflection into the best proper rotation. Vectors are
    not centred (see ``umeyama`` for point sets with a translation). Argument order
    as in scipy's ``Rotation.align_vectors(a, b)``: R maps b onto a.

    Primary pair (as scipy): one weight ``inf`` aligns that pair exactly (b_p / |b_p|
    onto a_p / |a_p|) and chooses the rotation about a_p that best aligns the others,
    the limit of a large finite weight. One pair (n = 1) is aligned the same way: the
    smallest rotation taking b to a, whatever its weight.

    Rank-deficient data get a fixed answer. Rank is decided against the rounding
    floor of H, G = (8 + sqrt(n)) eps sum_i w_i |a_i| |b_i|^T (entrywise |.|: each
    product rounds a few times, the sum's error grows like sqrt(n)), which bounds
    |fl(H) - H| entrywise: if s_2 <= || |U_2|^T G |V_2| || (U_2, V_2 the two smaller
    singular directions), all a_i lie on one line and all b_i on one line to rounding,
    the rotation about that line is free and the smallest rotation taking the b
    direction to the a direction is returned; if s_1 <= |G| (no data, all weights
    zero) the identity. Ill-conditioned full-rank data (a long thin cloud, one large
    weight) stay on the general path.

    Values never raise; where scipy raises they give NaN: NaN or Inf in a or b, NaN or
    negative weights, more than one infinite weight, a zero primary vector.

    Derivatives (jvp, vjp) are finite wherever the minimiser is unique, including
    noise-free data with repeated singular values; they are undefined where it is
    not (s_2 + det(U V^T) s_3 = 0, e.g. collinear data), and there the result is
    piecewise smooth.

    Args:
        a: target vectors, shape (..., n, 3).
        b: source vectors, shape (..., n, 3): the same n; leading axes broadcast.
        weights: non-negative weights, at most one ``inf`` (primary pair), shape
            (..., n), default all ones; cast to the data's dtype.
        return_sensitivity: also return scipy's sensitivity matrix.

    Returns:
        R, shape (..., 3, 3); with ``return_sensitivity``, (R, sensitivity), the latter
        (..., 3, 3) as scipy's: mean(w) (kappa I + H H^T) / zeta with the signed
        singular values s = (s_1, s_2, det(U V^T) s_3), kappa = s_1 s_2 + s_2 s_3 + s_3 s_1,
        zeta = (s_1 + s_2)(s_2 + s_3)(s_3 + s_1): proportional to the covariance of the
        error rotation vector, in a's frame. It is ``inf`` where the rotation is not
        fixed (rank <= 1, or zeta = 0) and NaN with a primary pair or one pair (scipy
        raises there) and for NaN input. For the residual use ``align_vectors_rmsd``.

    References:
        Kabsch 1976, Acta Cryst. A32; Wahba 1965, SIAM Review 7(3);
        Markley 1993, J. Astronaut. Sci. 41(2) (the sensitivity).

    Examples:
        >>> b = jnp.array([[1.0, 0.0, 0.0], [0.0, 1.0, 0.0]])
        >>> a = so3.apply(so3.rz(0.5), b)
        >>> print(so3.log(so3.align_vectors(a, b)).round(4))
        [0.  0.  0.5]
        >>> a = jnp.array([[0.0, 1.0, 0.0], [0.0, 1.0, 1.0], [0.0, 1.0, 1.0]])
        >>> b = jnp.array([[1.0, 0.0, 0.0], [1.0, 1.1, 0.0], [1.0, 0.9, 0.0]])
        >>> R, sensitivity = so3.align_vectors(a, b, return_sensitivity=True)
        >>> print(sensitivity.round(4))
        [[0.2 0.  0. ]
         [0.  1.5 1. ]
         [0.  1.  1. ]]
        >>> R = so3.align_vectors(a[:2], b[:2], jnp.array([jnp.inf, 1.0]))  # a_0 = R b_0
        >>> print(so3.apply(R, b[:2]).round(4))
        [[0.  1.  0. ]
         [0.  1.  1.1]]
    """
    a, b, w, dtype = _prepare_pairs("align_vectors", a, b, weights)
    R, H, s, generic, _, count = align_vectors_raw(a, b, w, weights is not None)
    if return_sensitivity:
        return R.astype(dtype), _sensitivity(H, s, generic, w, count).astype(dtype)
    return R.astype(dtype)


def align_vectors_rmsd(
    a: Real[ArrayLike, "*#batch n 3"],
    b: Real[ArrayLike, "*#batch n 3"],
    weights: Real[ArrayLike, "*#batch n"] | None = None,
) -> tuple[Float[Array, "*#batch 3 3"], Float[Array, "*#batch"]]:
    r"""``align_vectors`` and its weighted root-mean-square residual.

    rmsd = sqrt(sum_i w_i |a_i - R b_i|^2 / sum_i w_i), computed from the residuals
    themselves (exact to rounding for noise-free data), over the pairs of finite
    weight (a primary pair is left out, as in scipy's rssd). scipy's ``rssd`` is
    rmsd * sqrt(sum_i w_i). With no data (all weights zero) rmsd = 0; NaN where R is.

    Args:
        a: target vectors, shape (..., n, 3).
        b: source vectors, shape (..., n, 3).
        weights: non-negative weights, at most one ``inf``, shape (..., n), default all
            ones.

    Returns:
        (R, rmsd): shapes (..., 3, 3) and (...).

    Examples:
        >>> b = jnp.array([[1.0, 0.0, 0.0], [0.0, 1.0, 0.0]])
        >>> a = jnp.array([[0.0, 1.0, 0.0], [-1.0, 0.0, 0.0]]) * 2.0  # rz(pi/2), then scaled
        >>> R, rmsd = so3.align_vectors_rmsd(a, b)
        >>> print(so3.log(R).round(4), rmsd.round(4))
        [0.     0.     1.5708] 1.0
    """
    a, b, w, dtype = _prepare_pairs("align_vectors_rmsd", a, b, weights)
    R, _, _, _, w_fit, _ = align_vectors_raw(a, b, w, weights is not None)
    return R.astype(dtype), _rmsd(a, b, R, w_fit).astype(dtype)


def umeyama(
    a: Real[ArrayLike, "*#batch n 3"],
    b: Real[ArrayLike, "*#batch n 3"],
    weights: Real[ArrayLike, "*#batch n"] | None = None,
    with_scale: bool = True,
) -> tuple[Float[Array, "*#batch"], Float[Array, "*#batch 3 3"], Float[Array, "*#batch 3"]]:
    r"""The similarity (s, R, t) best mapping points b onto points a (Umeyama 1991).

    Minimises sum_i w_i |a_i - (s R b_i + t)|^2. With weighted centroids mu_a, mu_b,
    Sigma = sum_i w_i (a_i - mu_a)(b_i - mu_b)^T / W, W = sum_i w_i, and
    sigma_b^2 = sum_i w_i |b_i - mu_b|^2 / W:
    R = U diag(1, 1, det(U V^T)) V^T from Sigma = U D V^T, s = tr(R^T Sigma) / sigma_b^2
    (= tr(D S) / sigma_b^2), t = mu_a - s R mu_b. ``with_scale=False`` fixes s = 1: the
    rigid (Kabsch) fit, 6 degrees of freedom instead of 7.

    Degenerate data: R as in ``align_vectors`` on the centred points, with its rank
    tolerance (smallest rotation if they are collinear, identity if they coincide);
    s = 1 where the b points coincide (sigma_b = 0). Weights must be finite and
    non-negative; NaN, Inf or negative weights, and NaN or Inf points, give NaN.

    Args:
        a: target points, shape (..., n, 3).
        b: source points, shape (..., n, 3): the same n; leading axes broadcast.
        weights: non-negative weights, shape (..., n), default all ones.
        with_scale: estimate s (similarity) or fix s = 1 (rigid motion).

    Returns:
        (s, R, t): shapes (...), (..., 3, 3), (..., 3); a_i ≈ s R b_i + t.

    References:
        Umeyama 1991, "Least-squares estimation of transformation parameters between
        two point patterns", IEEE TPAMI 13(4), Eqs. (40)-(42).

    Examples:
        >>> b = jnp.array([[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]])
        >>> a = 2.0 * so3.apply(so3.rz(0.5), b) + jnp.array([[1.0, 2.0, 3.0]])
        >>> s, R, t = so3.umeyama(a, b)
        >>> print(s.round(4), so3.log(R).round(4), t.round(4))
        2.0 [0.  0.  0.5] [1. 2. 3.]
    """
    a, b, w, dtype = _prepare_pairs("umeyama", a, b, weights)
    total = jnp.sum(w, axis=-1)
    mu_a = safe_divide(_weighted_sum(w, a), total[..., None], 0.0)
    mu_b = safe_divide(_weighted_sum(w, b), total[..., None], 0.0)
    a_c = a - mu_a[..., None, :]
    b_c = b - mu_b[..., None, :]
    H = jnp.einsum("...n,...ni,...nj->...ij", w, a_c, b_c)
    R, _, _ = kabsch_raw(H, rounding_floor(w, a_c, b_c))
    if with_scale:
        var_b = jnp.einsum("...n,...ni,...ni->...", w, b_c, b_c)
        # The common factor 1/W cancels in tr(R^T Sigma) / sigma_b^2.
        s = safe_divide(jnp.einsum("...ij,...ij->...", R, H), var_b, 1.0)
    else:
        s = jnp.where(jnp.isnan(R[..., 0, 0]), jnp.nan, jnp.ones(R.shape[:-2], dtype=R.dtype))
    t = mu_a - s[..., None] * matvec_raw(R, mu_b)
    return s.astype(dtype), R.astype(dtype), t.astype(dtype)
