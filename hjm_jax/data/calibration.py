"""A calibrated camera as data, parsed and validated from SPEC's camera.json form.

NumPy only: this module is imported before JAX, so the command line can refuse a bad
calibration at once. `project_points` is the projection formula, written once for any array
module: NumPy here and in the renderer, `jax.numpy` in `hjm_jax.arm.projection.project`.
"""

from __future__ import annotations

from typing import Any, NamedTuple

import numpy as np

from hjm_jax.errors import InputError


class Camera(NamedTuple):
    """One calibrated view in OpenCV's convention: `x_cam = R @ X + t`.

    Attributes:
        K: (3, 3) intrinsics; a non-zero skew `K[0, 1]` is honoured.
        dist: (5,) distortion `[k1, k2, p1, p2, k3]`.
        R: (3, 3) rotation world -> camera.
        t: (3,) translation, mm.
        width, height: image size in pixels.
    """

    K: Any
    dist: Any
    R: Any
    t: Any
    width: Any
    height: Any

    @property
    def size(self) -> tuple[int, int]:
        return int(self.width), int(self.height)

    def to_dict(self) -> dict:
        """The camera.json form."""
        return {
            "width": int(self.width),
            "height": int(self.height),
            "K": np.asarray(self.K, float).tolist(),
            "dist": np.asarray(self.dist, float).tolist(),
            "R": np.asarray(self.R, float).tolist(),
            "t": np.asarray(self.t, float).tolist(),
        }


# Points nearer than this to the camera plane (mm) are flagged as not visible. Their projection
# is still finite: depth is clamped, so no inf or NaN reaches a likelihood.
MIN_DEPTH = 1.0
# Beyond this squared normalised radius the polynomial distortion model is meaningless
# (about 72 degrees off axis); such points are flagged too and evaluated at the boundary.
MAX_RADIUS2 = 9.0
# Pixel coordinates are clipped to this magnitude so later arithmetic stays finite.
MAX_PIXEL = 1e6


def project_points(camera: Camera, points: Any, xp: Any = np) -> tuple[Any, Any]:
    """Project world points (..., 3) to pixels (..., 2), as cv2.projectPoints but with skew.

    `x_cam = R X + t`, `x = x_cam[:2] / x_cam[2]`, distortion `[k1, k2, p1, p2, k3]`, then
    `u = fx x_d + s y_d + cx`, `v = fy y_d + cy`. Returns (pixels, visible): pixels always
    finite; visible False behind the camera or outside the distortion model's range.
    """
    R, t, K, dist = camera.R, camera.t, camera.K, camera.dist
    x_cam = points @ R.T + t
    depth = x_cam[..., 2]
    z = xp.maximum(depth, MIN_DEPTH)
    x, y = x_cam[..., 0] / z, x_cam[..., 1] / z
    r2 = x * x + y * y
    outside = r2 > MAX_RADIUS2
    shrink = xp.sqrt(MAX_RADIUS2 / xp.where(outside, r2, MAX_RADIUS2))
    x, y = x * shrink, y * shrink
    r2 = xp.minimum(r2, MAX_RADIUS2)
    k1, k2, p1, p2, k3 = dist[0], dist[1], dist[2], dist[3], dist[4]
    radial = 1.0 + r2 * (k1 + r2 * (k2 + r2 * k3))
    xd = x * radial + 2.0 * p1 * x * y + p2 * (r2 + 2.0 * x * x)
    yd = y * radial + p1 * (r2 + 2.0 * y * y) + 2.0 * p2 * x * y
    u = K[0, 0] * xd + K[0, 1] * yd + K[0, 2]
    v = K[1, 1] * yd + K[1, 2]
    uv = xp.clip(xp.stack([u, v], axis=-1), -MAX_PIXEL, MAX_PIXEL)
    return uv, (depth > MIN_DEPTH) & ~outside


def to_camera_frame(camera: Camera, points: Any) -> Any:
    """World mm -> camera frame mm, `R X + t`, for points (..., 3)."""
    return points @ camera.R.T + camera.t


def _array(value: Any, shapes: tuple[tuple[int, ...], ...], what: str, where: str) -> np.ndarray:
    try:
        arr = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError):
        raise InputError(f"{where}: {what} must be numbers") from None
    for shape in shapes:
        if arr.shape == shape:
            break
    else:
        want = " or ".join("x".join(map(str, s)) for s in shapes)
        raise InputError(f"{where}: {what} must be {want} numbers, got shape {list(arr.shape)}")
    if not np.all(np.isfinite(arr)):
        raise InputError(f"{where}: {what} holds a non-finite number")
    return arr


def rodrigues(rvec: np.ndarray) -> np.ndarray:
    """Rotation matrices (..., 3, 3) of Rodrigues vectors (..., 3) (axis times angle), as
    cv2.Rodrigues; the identity for a zero vector."""
    rvec = np.asarray(rvec, np.float64)
    theta = np.linalg.norm(rvec, axis=-1)[..., None, None]
    k = rvec / np.maximum(theta[..., 0], 1e-12)
    zero = np.zeros(k.shape[:-1])
    kx = np.stack(
        [
            np.stack([zero, -k[..., 2], k[..., 1]], -1),
            np.stack([k[..., 2], zero, -k[..., 0]], -1),
            np.stack([-k[..., 1], k[..., 0], zero], -1),
        ],
        -2,
    )
    return np.eye(3) + np.sin(theta) * kx + (1 - np.cos(theta)) * kx @ kx


def camera_from_dict(data: Any, where: str = "camera") -> Camera:
    """Validate SPEC's camera.json content and return a Camera (float64 NumPy arrays)."""
    if not isinstance(data, dict):
        raise InputError(f"{where}: expected a JSON object")
    for key in ("width", "height", "K", "t"):
        if key not in data:
            raise InputError(f"{where}: missing {key!r}")
    size = []
    for key in ("width", "height"):
        value = data[key]
        if isinstance(value, bool) or not isinstance(value, (int, float)) or value != int(value):
            raise InputError(f"{where}: {key} must be a whole number of pixels")
        if not 1 <= value <= 100_000:
            raise InputError(f"{where}: {key} must be between 1 and 100000, got {value}")
        size.append(int(value))
    K = _array(data["K"], ((3, 3),), "K", where)
    if K[0, 0] <= 0 or K[1, 1] <= 0:
        raise InputError(f"{where}: K must have positive focal lengths K[0][0], K[1][1]")
    if abs(K[1, 0]) > 1e-9 or abs(K[2, 0]) > 1e-9 or abs(K[2, 1]) > 1e-9 or abs(K[2, 2] - 1) > 1e-9:
        raise InputError(f"{where}: K must be upper triangular with K[2] = [0, 0, 1]")
    if "R" in data and "rvec" in data:
        raise InputError(f"{where}: give either R or rvec, not both")
    if "R" in data:
        R = _array(data["R"], ((3, 3),), "R", where)
    elif "rvec" in data:
        R = rodrigues(_array(data["rvec"], ((3,), (3, 1), (1, 3)), "rvec", where).reshape(3))
    else:
        raise InputError(f"{where}: missing 'R' (or 'rvec')")
    if np.abs(R.T @ R - np.eye(3)).max() > 1e-3 or np.linalg.det(R) <= 0:
        raise InputError(f"{where}: R is not a rotation (need |R^T R - I| <= 1e-3 and det R > 0)")
    t = _array(data["t"], ((3,), (3, 1), (1, 3)), "t", where).reshape(3)
    dist = data.get("dist")
    if dist is None:
        dist = np.zeros(5)
    else:
        dist = _array(dist, ((4,), (5,), (1, 4), (1, 5), (4, 1), (5, 1)), "dist", where).reshape(-1)
        dist = np.concatenate([dist, np.zeros(5 - dist.size)])
    return Camera(K=K, dist=dist, R=R, t=t, width=size[0], height=size[1])


def as_camera(camera: Any, where: str = "camera") -> Camera:
    """Accept a Camera or a camera.json-shaped dict and return a validated Camera."""
    if isinstance(camera, Camera):
        return camera_from_dict(camera.to_dict(), where)
    return camera_from_dict(camera, where)


class Board(NamedTuple):
    """A checkerboard: `cols` x `rows` inner corners, squares of `square` mm. Its frame has
    the first inner corner at the origin, x along a row, y down the columns, the board in z=0."""

    cols: int
    rows: int
    square: float

    def corners(self) -> np.ndarray:
        """(rows * cols, 3) inner corners in the board's frame, in OpenCV's detection order."""
        r, c = np.mgrid[0 : self.rows, 0 : self.cols]
        return np.stack([c.ravel(), r.ravel(), np.zeros(r.size)], 1) * self.square
