"""Test problems for pose fitting: synthetic batches (NumPy, float64) and BAL files."""

from __future__ import annotations

import os
from typing import NamedTuple

import numpy as np

import so3jax as so3


def _haar_rotations(rng: np.random.Generator, n: int) -> np.ndarray:
    """Haar-uniform rotation matrices (n, 3, 3) from normalised Gaussian quaternions."""
    q = rng.normal(size=(n, 4))
    return np.asarray(so3.quat.to_matrix(q / np.linalg.norm(q, axis=-1, keepdims=True)))


def rotate_about_axis(rng: np.random.Generator, R: np.ndarray, degrees: float) -> np.ndarray:
    """exp(angle a) R for random unit axes a: rotations exactly ``degrees`` away from R.

    Examples:
        >>> R0 = fitting.rotate_about_axis(np.random.default_rng(0), np.eye(3)[None], 90.0)
        >>> print(np.degrees(so3.distance(R0, np.eye(3))).round(6))
        [90.]
    """
    axis = rng.normal(size=R.shape[:-1])
    axis /= np.linalg.norm(axis, axis=-1, keepdims=True)
    return np.asarray(so3.exp(np.radians(degrees) * axis)) @ R


class RigidProblems(NamedTuple):
    """A batch of 3D-3D problems q_i = R p_i + t + noise (NumPy arrays, float64).

    P, Q: (batch, n, 3); R: (batch, 3, 3); t: (batch, 3); inlier: (batch, n) bool.
    """

    P: np.ndarray
    Q: np.ndarray
    R: np.ndarray
    t: np.ndarray
    inlier: np.ndarray


def synthetic_rigid_problems(
    rng: np.random.Generator,
    batch: int,
    n: int,
    noise: float = 0.01,
    outlier_fraction: float = 0.0,
) -> RigidProblems:
    """3D-3D problems: p ~ N(0, I), q = R p + t + N(0, noise^2 I), a fraction of gross outliers.

    R Haar-random, t ~ N(0, I); the outliers (exactly round(outlier_fraction n) per
    problem) are uniform in [-3, 3]^3 around t.

    Examples:
        >>> d = fitting.synthetic_rigid_problems(np.random.default_rng(0), 2, 10)
        >>> print(d.P.shape, d.Q.shape, d.R.shape)
        (2, 10, 3) (2, 10, 3) (2, 3, 3)
    """
    R = _haar_rotations(rng, batch)
    t = rng.normal(size=(batch, 3))
    P = rng.normal(size=(batch, n, 3))
    Q = np.einsum("bij,bnj->bni", R, P) + t[:, None, :] + noise * rng.normal(size=(batch, n, 3))
    inlier = np.ones((batch, n), bool)
    m = int(round(outlier_fraction * n))
    for b in range(batch if m else 0):
        idx = rng.choice(n, m, replace=False)
        inlier[b, idx] = False
        Q[b, idx] = t[b] + rng.uniform(-3, 3, size=(m, 3))
    return RigidProblems(P, Q, R, t, inlier)


class PnPProblems(NamedTuple):
    """A batch of camera-pose problems (NumPy, float64): world points X (batch, n, 3),
    pixels uv (batch, n, 2), the world-to-camera pose R (batch, 3, 3), t (batch, 3),
    and the pinhole intrinsics (fx, fy, cx, cy)."""

    X: np.ndarray
    uv: np.ndarray
    R: np.ndarray
    t: np.ndarray
    intrinsics: np.ndarray


def synthetic_pnp_problems(
    rng: np.random.Generator,
    batch: int,
    n: int,
    noise_px: float = 1.0,
    intrinsics: tuple[float, float, float, float] = (500.0, 500.0, 320.0, 240.0),
) -> PnPProblems:
    """Points uniform in a 2 x 2 x 2 box at depth 4 to 6 before a pinhole camera, 1 px noise.

    Examples:
        >>> d = fitting.synthetic_pnp_problems(np.random.default_rng(0), 2, 10)
        >>> print(d.X.shape, d.uv.shape, d.intrinsics)
        (2, 10, 3) (2, 10, 2) [500. 500. 320. 240.]
    """
    R = _haar_rotations(rng, batch)
    t = rng.normal(size=(batch, 3))
    P_cam = rng.uniform([-1, -1, 4], [1, 1, 6], size=(batch, n, 3))
    X = np.einsum("bji,bnj->bni", R, P_cam - t[:, None, :])
    K = np.asarray(intrinsics, np.float64)
    uv = P_cam[..., :2] / P_cam[..., 2:] * K[:2] + K[2:]
    uv = uv + noise_px * rng.normal(size=(batch, n, 2))
    return PnPProblems(X, uv, R, t, K)


def synthetic_planar_pnp_problems(
    rng: np.random.Generator,
    batch: int,
    n: int,
    noise_px: float = 1.0,
    intrinsics: tuple[float, float, float, float] = (500.0, 500.0, 320.0, 240.0),
) -> PnPProblems:
    """Points uniform on a 2 x 2 square before a pinhole camera: its centre at depth 5
    to 6 within 0.2 of the optical axis, its normal tilted up to 60 degrees from it (a
    planar target, all of it in a 640 x 480 image at the default intrinsics). The pose
    is Haar-random, t ~ N(0, I); ``noise_px = 0`` draws no noise.

    Examples:
        >>> d = fitting.synthetic_planar_pnp_problems(np.random.default_rng(0), 2, 4)
        >>> P = np.einsum("bij,bnj->bni", d.R, d.X) + d.t[:, None]
        >>> spread = np.linalg.svd(P[0] - P[0].mean(0), compute_uv=False)
        >>> print(d.X.shape, bool(spread[2] < 1e-5 * spread[0]))  # coplanar
        (2, 4, 3) True
    """
    R = _haar_rotations(rng, batch)
    t = rng.normal(size=(batch, 3))
    centre = rng.uniform([-0.2, -0.2, 5.0], [0.2, 0.2, 6.0], size=(batch, 3))
    tilt = np.radians(rng.uniform(0.0, 60.0, size=batch))
    azimuth = rng.uniform(0.0, 2 * np.pi, size=batch)
    normal = np.stack(
        [np.sin(tilt) * np.cos(azimuth), np.sin(tilt) * np.sin(azimuth), np.cos(tilt)], -1
    )
    e1 = np.cross(normal, rng.normal(size=(batch, 3)))
    e1 /= np.linalg.norm(e1, axis=-1, keepdims=True)
    e2 = np.cross(normal, e1)
    ab = rng.uniform(-1.0, 1.0, size=(batch, n, 2))
    P_cam = centre[:, None] + ab[..., :1] * e1[:, None] + ab[..., 1:] * e2[:, None]
    X = np.einsum("bji,bnj->bni", R, P_cam - t[:, None, :])
    K = np.asarray(intrinsics, np.float64)
    uv = P_cam[..., :2] / P_cam[..., 2:] * K[:2] + K[2:]
    if noise_px:
        uv = uv + noise_px * rng.normal(size=(batch, n, 2))
    return PnPProblems(X, uv, R, t, K)


def start_about_centroid(
    rng: np.random.Generator, X: np.ndarray, R: np.ndarray, t: np.ndarray, degrees: float
) -> tuple[np.ndarray, np.ndarray]:
    """A start ``degrees`` from (R, t), turned about the cloud's centroid.

    R0 = exp(angle a) R and t0 such that R0 mean(X) + t0 = R mean(X) + t: the cloud stays
    where it was in the camera frame, only turned.

    Examples:
        >>> X = np.random.default_rng(1).normal(size=(1, 5, 3))
        >>> R0, t0 = fitting.start_about_centroid(np.random.default_rng(0), X, np.eye(3)[None],
        ...                                       np.zeros((1, 3)), 30.0)
        >>> print(np.allclose(X.mean(1) @ R0[0].T + t0, X.mean(1)))
        True
    """
    R0 = rotate_about_axis(rng, R, degrees)
    c = X.mean(axis=-2)
    t0 = np.einsum("bij,bj->bi", R, c) + t - np.einsum("bij,bj->bi", R0, c)
    return R0, t0


class BALProblem(NamedTuple):
    """A bundle-adjustment problem in the BAL format (NumPy arrays).

    camera_index, point_index: (n_obs,); uv: (n_obs, 2); rotvec, t: (n_cam, 3) (the
    world-to-camera pose, Rodrigues vector); camera: (n_cam, 3) = (f, k1, k2);
    points: (n_pts, 3).
    """

    camera_index: np.ndarray
    point_index: np.ndarray
    uv: np.ndarray
    rotvec: np.ndarray
    t: np.ndarray
    camera: np.ndarray
    points: np.ndarray


def load_bal(path: str | os.PathLike) -> BALProblem:
    """Read a BAL file (Agarwal et al. 2010).

    Layout: "n_cameras n_points n_observations", then one "camera point x y" line per
    observation, then 9 numbers per camera (Rodrigues rotation vector, translation,
    f, k1, k2), then 3 per point.

    Raises:
        ValueError: naming the file: a malformed header, a value that is not a
            number, too few values, or an index out of range.

    Examples:
        >>> import os, tempfile
        >>> path = os.path.join(tempfile.mkdtemp(), "one.txt")
        >>> _ = open(path, "w").write("1 1 1\\n0 0 50.0 0.0\\n0 0 0 0 0 0 500 0 0\\n-0.5 0 -5\\n")
        >>> bal = fitting.load_bal(path)
        >>> print(bal.uv, bal.camera)
        [[50.  0.]] [[500.   0.   0.]]
    """
    with open(path, encoding="utf-8", errors="strict") as fh:
        tokens = fh.read().split()
    try:
        n_cam, n_pts, n_obs = (int(x) for x in tokens[:3])
        values = np.array(tokens[3:], dtype=np.float64)
    except (ValueError, TypeError) as err:
        raise ValueError(f"{path}: not a BAL file ({err})") from None
    need = 4 * n_obs + 9 * n_cam + 3 * n_pts
    if min(n_cam, n_pts, n_obs) <= 0 or values.size < need:
        raise ValueError(
            f"{path}: the header announces {n_cam} cameras, {n_pts} points and {n_obs} "
            f"observations ({need} values), the file has {values.size} values"
        )
    obs = values[: 4 * n_obs].reshape(n_obs, 4)
    cams = values[4 * n_obs : 4 * n_obs + 9 * n_cam].reshape(n_cam, 9)
    pts = values[4 * n_obs + 9 * n_cam : need].reshape(n_pts, 3)
    camera_index, point_index = obs[:, 0].astype(np.int64), obs[:, 1].astype(np.int64)
    if (
        camera_index.min() < 0
        or camera_index.max() >= n_cam
        or point_index.min() < 0
        or (point_index.max() >= n_pts)
    ):
        raise ValueError(f"{path}: an observation's camera or point index is out of range")
    return BALProblem(
        camera_index, point_index, obs[:, 2:], cams[:, :3], cams[:, 3:6], cams[:, 6:], pts
    )


class CameraProblems(NamedTuple):
    """One PnP problem per camera of a BAL problem, padded to the largest observation
    count: X (n_cam, m, 3), uv (n_cam, m, 2), weights (n_cam, m) (0 = padding), the
    file's R (n_cam, 3, 3) and t (n_cam, 3), camera (n_cam, 3) = (f, k1, k2)."""

    X: np.ndarray
    uv: np.ndarray
    weights: np.ndarray
    R: np.ndarray
    t: np.ndarray
    camera: np.ndarray


def bal_pose_problems(bal: BALProblem) -> CameraProblems:
    """Each camera's observations and the file's points as a padded batch of PnP problems.

    Examples:
        >>> bal = fitting._data.BALProblem(np.array([0, 0, 1]), np.array([0, 1, 1]),
        ...     np.zeros((3, 2)), np.zeros((2, 3)), np.zeros((2, 3)), np.ones((2, 3)),
        ...     np.eye(3)[:2])
        >>> print(fitting.bal_pose_problems(bal).weights)
        [[1. 1.]
         [1. 0.]]
    """
    n_cam = len(bal.rotvec)
    counts = np.bincount(bal.camera_index, minlength=n_cam)
    m = int(counts.max())
    X = np.zeros((n_cam, m, 3))
    uv = np.zeros((n_cam, m, 2))
    weights = np.zeros((n_cam, m))
    for c in range(n_cam):
        idx = np.flatnonzero(bal.camera_index == c)
        if idx.size == 0:
            continue
        # Padding repeats the first observation with weight 0: finite wherever it is.
        idx = np.concatenate([idx, np.full(m - len(idx), idx[0])])
        X[c] = bal.points[bal.point_index[idx]]
        uv[c] = bal.uv[idx]
        weights[c, : counts[c]] = 1.0
    R = np.asarray(so3.exp(bal.rotvec))
    return CameraProblems(X, uv, weights, R, bal.t, bal.camera)
